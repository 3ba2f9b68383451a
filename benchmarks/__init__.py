"""dosrl's benchmarks (benchmarks/README.md): a package, so that the tests import the large-N
family generator as ``benchmarks.large_n_family``. Run a script as a file
(``python benchmarks/bench_exact.py``) or a module (``python -m benchmarks.bench_exact``)."""
