"""The benchmarks, each measuring a package from above it: `mimir bench NAME` runs one."""
