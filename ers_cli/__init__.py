"""The `ers` command line: a thin shell over `pipelines`."""
