"""The C++ CS184 baseline (benchmarks/cs184_cpp/cs184_step.cpp) against warpcloth.cs184.CS184Reference.

The benchmark's C++ baseline is only a fair stand-in for "a CS184 solution" if it computes CS184's step; the Warp
reference is held to the homework's semantics, so the two must agree state for state. Both step in float64 with
the same operations in nearly the same order (the C++ takes ``unit()`` as a multiplication by 1 / norm, as CMU462's
Vector3D does, and walks a bucket in the other order), so they agree to rounding until chaos amplifies it.
"""

from __future__ import annotations

import importlib.util
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from warpcloth import load_scene
from warpcloth.cs184 import CS184Reference

ROOT = Path(__file__).resolve().parent.parent


def _baseline_module():
    # benchmarks/ is not installed with warpcloth; load the helper by path so that the test runs from any folder.
    spec = importlib.util.spec_from_file_location("_cs184_cpp", ROOT / "benchmarks" / "cs184_cpp.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses looks the module up while building the class
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def cs184_cpp():
    if shutil.which("g++") is None:
        pytest.skip("g++ is not installed: the C++ CS184 baseline cannot be compiled")
    module = _baseline_module()
    assert module.compile_baseline() is not None, "g++ is present but the baseline did not compile"
    return module


@pytest.mark.parametrize("name, frames, bound", [("plane", 10, 1e-12), ("pinned2", 10, 1e-12)])
def test_cpp_baseline_matches_cs184_reference(cs184_cpp, name, frames, bound):
    # Measured on this machine after 10 frames (300 steps): plane 0 (bit for bit: before contact the cloth falls
    # as a rigid sheet, every spring at its rest length, so the differently rounded force expressions give the
    # same zeros), pinned2 7.8e-15. After 1 s (90 frames) the gaps are still rounding: plane 1.6e-15 (in contact),
    # pinned2 2.4e-13, pinned4 9.9e-14, sphere 7.7e-9 (the impact amplifies rounding). A semantic change is far
    # above the bound: in the C++ alone, damping 0.21 instead of 0.2 moves masses by 4.5e-4 in these 10 frames,
    # bending off by 3.5e-3, ks 5001 instead of 5000 by 1.8e-6. The bound leaves room for another compiler's
    # rounding.
    scene = load_scene(ROOT / "scenes" / f"{name}.json")
    run = cs184_cpp.run_baseline(scene, frames, warmup=0, dump=True)
    ref = CS184Reference(scene)
    for _ in range(frames):
        ref.advance_frame()
    assert run.positions.shape == (scene.cloth.num_points, 3)
    assert np.abs(run.positions - ref.positions).max() <= bound
    assert np.allclose(run.mean_position, ref.positions.mean(axis=0), rtol=0.0, atol=1e-12)
    assert run.ms_median > 0.0
