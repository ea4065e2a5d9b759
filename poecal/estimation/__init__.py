"""Estimation: residuals (``residual``, ``compiled``), identifiability (``identify``), the prior whose scale
the data chooses (``prior``), solvers (``solve``), errors against a truth (``evaluate``)."""

__all__ = []
