"""CUDA graphs of taped segments (warpcloth/diff/segment_graph.py) give the gradients the plain launches give."""

import numpy as np
import pytest

import warpcloth
from warpcloth.diff.loss import load_target
from warpcloth.diff.rollout import Rollout
from warpcloth.diff.segment_graph import SegmentGraphs

from cases import small


def test_graphs_are_off_on_the_cpu_and_every_body_runs():
    graphs = SegmentGraphs("cpu", enabled=True)
    runs = []
    for _ in range(3):
        graphs.run("key", lambda: runs.append(1))
    assert not graphs.enabled and len(runs) == 3 and len(graphs) == 0


def test_graph_true_with_self_collision_on_the_tape_is_refused():
    # The hand-written adjoint replays graphs of its own; the tape's pair lists are checked on the host.
    with pytest.raises(ValueError, match="pair lists"):
        Rollout(small("selfCollision"), graph=True, adjoint="tape")


@pytest.mark.parametrize("checkpoint", [None, 7])
def test_replayed_segments_give_the_launches_gradients(device, checkpoint):
    if device == "cpu":
        pytest.skip("CUDA graphs: run with --devices=cuda:0")
    scene = small("sphere").with_simulation(self_collision=False)
    frames = 4
    truth = warpcloth.Simulator(scene.with_cloth(ks=4000.0, damping=0.3), precision="float64").rollout(frames)
    target = load_target(truth, scene.cloth.num_points)
    rollouts = {g: Rollout(scene, device=device, precision="float64", checkpoint=checkpoint, graph=g, adjoint="tape")
                for g in (False, True)}
    # Three materials: the first run of each segment, its capture, and a replay with a material the capture
    # never saw.
    for ks, damping in ((5000.0, 0.002), (4500.0, 0.003), (3000.0, 0.0025)):
        values = {"ks": ks, "damping": damping}
        plain, graphed = (rollouts[g].evaluate(values, target, frames) for g in (False, True))
        assert graphed.loss == pytest.approx(plain.loss, rel=1e-12)
        for name in ("ks", "damping", "mass"):
            assert np.all(plain.grad[name] != 0.0)
            np.testing.assert_allclose(graphed.grad[name], plain.grad[name], rtol=1e-12)
        loss_only = rollouts[True].evaluate(values, target, frames, grad=False)
        assert loss_only.loss == pytest.approx(plain.loss, rel=1e-12)
    assert len(rollouts[True].graphs) >= 2
