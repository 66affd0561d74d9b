"""`dcuav run` and `dcuav gcu` (filled in by the GCU issues)."""


def register(sub) -> None:
    return None
