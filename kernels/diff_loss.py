"""The fitting loss: weighted squared distances between simulated and target positions, summed in float64."""


import functools

import warp as wp

from .stencil import vector_type


@functools.cache
def squared_distance_kernel(dtype):
    vec3 = vector_type(dtype)

    @wp.kernel(module="unique")
    def squared_distance(
        # Model:
        weight: wp.float64,  # 1 / (frames counted * points)
        target: wp.array(dtype=vec3),  # (N,) target positions of one frame
        # State in:
        x_in: wp.array(dtype=vec3),  # (copies * N,)
        # Out:
        loss: wp.array(dtype=wp.float64),  # (copies,): accumulated
    ):
        tid = wp.tid()
        n = target.shape[0]
        copy = tid // n
        d = x_in[tid] - target[tid - copy * n]
        wp.atomic_add(loss, copy, weight * wp.float64(wp.dot(d, d)))

    return squared_distance
