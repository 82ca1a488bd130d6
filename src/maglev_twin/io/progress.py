"""Progress bars on stderr (tqdm), shown only to a person watching a terminal.

A bar is drawn when it is enabled (the commands pass ``not args.quiet``) and stderr is a
terminal; otherwise the returned object counts silently, so callers never branch on it::

    with progress(total=len(points), desc="sweep", unit="point") as bar:
        for chunk in chunks:
            ...
            bar.update(len(chunk))
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from tqdm import tqdm


def shown(enabled: bool = True) -> bool:
    """True if a bar asked for with `enabled` is drawn: stderr is a terminal."""
    return enabled and sys.stderr.isatty()


def progress(total: int, desc: str, enabled: bool = True, *, initial: int = 0,
             unit: str = "it") -> tqdm:
    """A bar over `total` units (a context manager; `update(n)` adds n done).

    initial: units already done (e.g. resumed work); drawn on stderr only when
    `shown(enabled)`. tqdm is imported here, not with this module (30 ms: a short command
    that never draws a bar need not pay it).
    """
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, initial=initial, unit=unit, file=sys.stderr,
                disable=not shown(enabled), dynamic_ncols=True, unit_scale=total >= 10_000)


__all__ = ["progress", "shown"]
