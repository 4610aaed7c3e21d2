"""Warp kernels of warpcloth, one physics concern per file, built by factories specialised per precision and scene.

Each factory returns a kernel compiled for one float type (``wp.float32`` or ``wp.float64``) and, where a scene
decides it, for the stages it contains (for example only the enabled spring types). Factories are cached, so the
same specialisation is built once per process and Warp's kernel cache keeps the compiled code between runs.

Stencil stages come in two forms. Gather kernels (one thread per mass, no atomics) serve CUDA and the
differentiable solver. The CPU forward solver runs scatter kernels instead (one thread per grid row; each spring or
pair evaluated once and added to both masses with atomics, which on the CPU run in order), applies the summed
corrections with accumulate.py, and finds self-collision pairs in a neighbour list kept across steps
(neighbour_list.py). launch.py replays recorded launches for it.
"""
