"""Command-line entry points of vln_policy: ``vln-navigate``, ``vln-train``, ``vln-eval``."""
