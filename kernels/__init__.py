"""Warp kernels of warpcloth, one physics concern per file, built by factories specialised per precision and scene.

Each factory returns a kernel compiled for one float type (``wp.float32`` or ``wp.float64``) and, where a scene
decides it, for the stages it contains (for example only the enabled spring types). Factories are cached, so the
same specialisation is built once per process and Warp's kernel cache keeps the compiled code between runs.
"""
