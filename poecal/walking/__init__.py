"""Walking data: logs and bags in (``data``, ``rosbag``), support phases (``support``), synchronisation
(``sync``), measurement pairs (``pairs``)."""

__all__ = []
