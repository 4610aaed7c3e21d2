"""What a thread of the two gather passes does (kernels/grid_step.py): one mass's Verlet step or Provot correction,
read as kernels/grid_mass.py's funcs read the positions, written to the mass's x and v.
"""


import functools

import warp as wp

from .collide import colliders_struct, sphere_hold_func
from .grid_mass import advance_func, position_func, provot_mean_func, state_access_funcs, vec6
from .stencil import pinned_func, vector_type


@functools.cache
def verlet_mass_func(dtype, directions: tuple[int, ...], *, uniform_rest: bool, has_pins: bool, plane: bool,
                     sphere: bool, split: bool, reciprocal_root: bool = False):
    """``verlet_mass(xs, m, px, py, nw, nh, copy, ..., v_in, x_out, v_out)``: the Verlet pass at mass (px, py) of
    ``copy``, state index ``m``: gravity, springs, Verlet and the colliders (:func:`advance_func`), x and v written;
    a pinned mass keeps its position with a zero displacement. ``split``: a forward pass (the interior form where it
    applies, the state read and written through its pointer)."""
    vec3 = vector_type(dtype)
    is_pinned = pinned_func(has_pins)
    advance = advance_func(dtype, directions, uniform_rest=uniform_rest, plane=plane, sphere=sphere, split=split,
                           direct=split, reciprocal_root=reciprocal_root)
    position = position_func(dtype, direct=split)
    read, write = state_access_funcs(dtype, direct=split)

    @wp.func
    def verlet_mass(xs: wp.array(dtype=vec3), m: int, px: int, py: int, nw: int, nh: int, copy: int,
                    rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), pinned: wp.array(dtype=wp.int32),
                    ks: wp.array(dtype=dtype), damping: wp.array(dtype=dtype), mass: wp.array(dtype=dtype),
                    gravity: vec3, dt: dtype, colliders: colliders_struct(dtype),
                    plane_friction: wp.array(dtype=dtype), sphere_friction: wp.array(dtype=dtype),
                    v_in: wp.array(dtype=vec3), x_out: wp.array(dtype=vec3), v_out: wp.array(dtype=vec3)):
        i = py * nw + px
        x = position(xs, m)
        v = vec3(dtype(0.0))
        if is_pinned(pinned, i) == 0:
            x, v = advance(xs, m, x, read(v_in, m), px, py, nw, nh, i, copy, rest_length, rest_uniform, ks, damping,
                           mass, gravity, dt, colliders, plane_friction, sphere_friction)
        write(x_out, m, x)
        write(v_out, m, v)

    return verlet_mass


@functools.cache
def provot_mass_func(dtype, *, uniform_rest: bool, has_pins: bool, split: bool, v_in_place: bool = False,
                     sphere: bool = False):
    """``provot_mass(xs, m, px, py, nw, nh, rest_length, rest_uniform, pinned, colliders, v_in, x_out, v_out)``: the
    Provot pass at mass (px, py), state index ``m`` (``split`` as in :func:`verlet_mass_func`): x and v corrected by
    the mean correction of its over-stretched springs (none for a pinned mass); ``sphere``: then moved onto the
    sphere if the correction left it inside (kernels/collide.py ``sphere_hold_func``).

    ``v_in_place``: ``v_out`` is ``v_in``, and only a corrected mass's v is read and written (a mass's v is its
    own: no neighbour reads it); most masses need no correction, so the pass mostly moves x alone."""
    vec3 = vector_type(dtype)
    is_pinned = pinned_func(has_pins)
    provot_mean = provot_mean_func(dtype, uniform_rest=uniform_rest, has_pins=has_pins, split=split, direct=split)
    hold = sphere_hold_func(dtype)
    position = position_func(dtype, direct=split)
    read, write = state_access_funcs(dtype, direct=split)

    @wp.func
    def provot_mass(xs: wp.array(dtype=vec3), m: int, px: int, py: int, nw: int, nh: int,
                    rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), pinned: wp.array(dtype=wp.int32),
                    colliders: colliders_struct(dtype), v_in: wp.array(dtype=vec3), x_out: wp.array(dtype=vec3),
                    v_out: wp.array(dtype=vec3)):
        i = py * nw + px
        x = position(xs, m)
        delta = vec3(dtype(0.0))
        if is_pinned(pinned, i) == 0:
            delta = provot_mean(xs, m, x, px, py, nw, nh, i, rest_length, rest_uniform, pinned)
            if wp.static(sphere):
                delta = hold(x + delta, colliders.sphere_origin, colliders.sphere_radius) - x
        write(x_out, m, x + delta)
        if wp.static(v_in_place):
            if delta[0] != dtype(0.0) or delta[1] != dtype(0.0) or delta[2] != dtype(0.0):
                write(v_out, m, read(v_out, m) + delta)
        else:
            write(v_out, m, read(v_in, m) + delta)

    return provot_mass
