"""One-off probes (oracles built on the exact solution): benchmarks/README.md."""
