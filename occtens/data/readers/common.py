"""What every reader shares: the end of a conversion, which either collects or raises.

``check-data`` wants every problem of a layout listed, and every other command wants a clean
index or one error; each reader builds its index and its list of problems, then hands both to
:func:`finish_index`. :func:`time_order_problems` is the one time-order check of a scene's frames.
"""

from __future__ import annotations

from typing import Sequence

from occtens.data.index import Frame, SceneIndex

__all__ = ["finish_index", "time_order_problems"]


def time_order_problems(frames: Sequence[Frame], where: str, after: str) -> list[str]:
    """Problems of a scene's frames listed out of time order or with a repeated timestamp.

    Readers keep the listing order (reordering would hide a file that is not what it claims to
    be), so each reports every such pair; ``where`` starts each message (file and scene), and
    ``after`` is the reader's word for "listed after" in the out-of-order message.
    """
    out: list[str] = []
    for i in range(1, len(frames)):
        a, b = frames[i - 1], frames[i]
        if b.timestamp == a.timestamp:
            out.append(f"{where}: duplicated timestamp {b.timestamp} (tokens {a.token}, {b.token})")
        elif b.timestamp < a.timestamp:
            out.append(
                f"{where}: frames out of time order (token {b.token} at {b.timestamp} "
                f"{after} {a.token} at {a.timestamp})"
            )
    return out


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
