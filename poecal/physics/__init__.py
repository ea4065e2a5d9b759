"""Physics: walks and plans under contact dynamics (MuJoCo), with the truth known."""

__all__: list[str] = []
