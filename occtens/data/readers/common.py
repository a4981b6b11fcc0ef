"""What every reader shares: the end of a conversion, which either collects or raises.

``check-data`` wants every problem of a layout listed, and every other command wants a clean
index or one error; each reader builds its index and its list of problems, then hands both to
:func:`finish_index`.
"""

from __future__ import annotations

from occtens.data.index import SceneIndex

__all__ = ["finish_index"]


def finish_index(idx: SceneIndex, collected: list[str], problems: list[str] | None,
                 error: type[ValueError], where: str) -> SceneIndex:
    """With ``problems`` a list: append ``collected`` to it and return ``idx`` unvalidated.

    Otherwise raise ``error`` listing ``collected``, or return ``idx`` validated (naming ``where``).
    """
    if problems is not None:
        problems.extend(collected)
        return idx
    if collected:
        raise error("; ".join(collected))
    return idx.validate(where)
