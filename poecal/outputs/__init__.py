"""Outputs: the result folder (``results``), the report (``report``), generated C (``codegen``)."""

__all__ = []
