"""`run_jit`: `jax.jit` for a test's own long training loop, compiled at XLA's default backend optimisation.

The suite compiles everything else with LLVM's optimisations off (`tests/conftest.py`: it is compile-bound), which
makes a loop of many steps run slower: test_expert's LoRA loop (300 steps) took 0.27 s a step at level 0 and
0.10 s at level 2, for about the same compile time (5 s), on this 2-core CPU.
"""

import functools

import jax

run_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 2})
