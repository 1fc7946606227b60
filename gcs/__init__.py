"""Coverage supervisor: the coverage core, barriers, QP, offline simulator, logs and vehicle links."""

__version__ = "0.1.0"
