"""The application on top of the packages: the `mimir` command, the session runner, env composition
and the benchmarks. Everything may be imported from here; nothing below imports it."""
