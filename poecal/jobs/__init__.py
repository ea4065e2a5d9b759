"""The jobs behind the commands: ``calibrate``, ``clock`` (camera lag), ``demo``, ``study`` and the others."""

__all__ = []
