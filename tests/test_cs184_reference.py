"""warpcloth against CS184's own sequential, in-place step (warpcloth.cs184.CS184Reference).

The parallel solver applies self-collision and Provot in an order-independent form, so it cannot match CS184 bit
for bit; these tests bound how far the shapes and behaviours differ. Figures measured on this machine are in the
comments; the bounds leave room above them.
"""

from pathlib import Path

import numpy as np
import pytest

from warpcloth import Simulator, load_scene
from warpcloth.cs184 import CS184Reference

SCENES = Path(__file__).resolve().parent.parent / "scenes"


def both(name, frames):
    sc = load_scene(SCENES / f"{name}.json")
    return sc, CS184Reference(sc).rollout(frames), Simulator(sc, precision="float64").rollout(frames)


def test_reference_step_matches_ours_where_order_does_not_matter():
    # Without self-collision and before any spring is over-stretched, both forms compute the same step.
    sc = load_scene(SCENES / "plane.json").with_simulation(self_collision=False)
    ref, ours = CS184Reference(sc), Simulator(sc, precision="float64")
    for _ in range(20):
        ref.step()
        ours.step()
    assert np.abs(ref.positions - ours.positions).max() < 1e-12


@pytest.mark.parametrize("name, rms_bound, max_bound", [("pinned2", 0.012, 0.04), ("pinned4", 0.008, 0.012)])
def test_resting_shapes_match_cs184(name, rms_bound, max_bound):
    # Measured after 3 s: pinned2 rms 7.9 mm, max 27 mm (ours sags 4.5 mm lower: one averaged Provot pass clamps
    # less than CS184's sequential one); pinned4 rms 4.0 mm, max 6.3 mm.
    sc, ref, ours = both(name, 270)
    assert np.abs(ref[-1] - ref[-2]).max() * 90 < 0.02 and np.abs(ours[-1] - ours[-2]).max() * 90 < 0.02  # at rest
    d = np.linalg.norm(ref[-1] - ours[-1], axis=1)
    assert np.sqrt((d**2).mean()) < rms_bound and d.max() < max_bound
    pins = list(sc.cloth.pinned_indices)
    assert np.array_equal(ref[-1, pins], ours[-1, pins])


def test_sphere_drape_matches_cs184():
    # The folds of the drape differ (rms 3.5 cm after 2 s), but where the cloth hangs and rests agrees.
    sc, ref, ours = both("sphere", 180)
    o = np.array(sc.sphere.origin)
    for traj in (ref, ours):
        on_top = np.linalg.norm(traj[-1] - o, axis=1) < sc.sphere.radius + 0.01
        assert 0.1 < on_top.mean() < 0.6
    # Measured: 27% and 29% of the masses on the sphere, lowest points 11 mm apart, mean heights 1.4 mm apart.
    assert abs(ref[-1, :, 1].min() - ours[-1, :, 1].min()) < 0.02
    assert abs(ref[-1, :, 1].mean() - ours[-1, :, 1].mean()) < 0.005
