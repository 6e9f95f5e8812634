"""The `t2s` command line."""
