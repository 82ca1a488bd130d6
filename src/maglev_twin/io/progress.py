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

from tqdm import tqdm


def progress(total: int, desc: str, enabled: bool = True, *, initial: int = 0,
             unit: str = "it") -> tqdm:
    """A bar over `total` units (a context manager; `update(n)` adds n done).

    initial: units already done (e.g. resumed work); drawn on stderr only when `enabled`
    and stderr is a terminal.
    """
    shown = enabled and sys.stderr.isatty()
    return tqdm(total=total, desc=desc, initial=initial, unit=unit, file=sys.stderr,
                disable=not shown, dynamic_ncols=True, unit_scale=total >= 10_000)


__all__ = ["progress"]
