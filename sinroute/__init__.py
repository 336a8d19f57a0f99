"""sinroute: plan UAV flights through cellular coverage.

The command line (``sinroute.cli``) sits on top of the three packages ``maps`` (geometry),
``raytrace`` (channels) and ``planner`` (paths) and holds no science of its own.
"""

__version__ = "0.1.0"
