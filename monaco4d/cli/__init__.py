"""The ``monaco4d`` command line: the one composition root that knows every package."""
