"""The ``lidartouch`` command line: one module per sub-command, each with ``add_parser`` and ``run``."""
