import zenoh  # noqa: F401  (probe: exits non-zero under --python-exit-code 1 if missing)
