"""twin: a digital twin for quadrotors.

The core (this package) holds plain numerics: the vehicle model, B-splines, integrators and
telemetry records. MAVLink and MCAP live in ``twin.adapters`` (folder ``adapters/``), datasets
in ``twin.datasets`` (``datasets/``) and the command line in ``twin.cli`` (``cli/``).
"""

__version__ = "0.1.0"
