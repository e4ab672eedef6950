"""The one root of fovswarm's exceptions.

Every error that fovswarm raises on purpose derives from :class:`SwarmError`, so a
caller that embeds the runtime can catch all of them in one place. Each class keeps the
builtin base that callers already rely on (``ValueError`` for bad input, ``RuntimeError``
for a failing process or link), so ``except ValueError`` keeps working.
"""

from __future__ import annotations

__all__ = ["SwarmError"]


class SwarmError(Exception):
    """Root of every exception that fovswarm raises on purpose."""
