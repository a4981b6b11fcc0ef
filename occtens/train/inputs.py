"""A run folder knows its inputs: ``run.json`` records the checksums of the data it trained on.

``inputs`` in ``RUN_DIR/run.json`` holds :func:`occtens.data.fingerprint.input_checksums` of the
index and the splits the run reads (train, then val). A resume compares them with ``--data``'s
before anything is written: other data is refused with both checksums in the message, because
continuing a run on other data (or, for the world model, on the old data's token cache while the
record names the new data) gives weights whose record is false. An explicit flag
(``--allow-new-data`` for the tokenizer, ``--retokenize`` for the world model) continues on the
new data and says so; the record then names the new data, and every invocation in ``run.json``
keeps the data checksum it ran on.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from occtens.train.trainer import check_fresh_run_dir, holds_training_run

__all__ = ["INPUTS_KEY", "RUN_RECORD", "DataChangedError", "recorded_inputs", "check_run_inputs"]

INPUTS_KEY = "inputs"
RUN_RECORD = "run.json"


class DataChangedError(ValueError):
    """``--resume`` with other data than the run trained on, without the flag that allows it."""


def recorded_inputs(run_dir: str | Path) -> dict[str, Any] | None:
    """The ``inputs`` record of ``run_dir/run.json``; None when there is none (no record, or an older one)."""
    try:
        rec = json.loads((Path(run_dir) / RUN_RECORD).read_text()).get(INPUTS_KEY)
    except (OSError, ValueError, AttributeError):
        return None
    return rec if isinstance(rec, dict) and isinstance(rec.get("data_sha256"), str) else None


def _short(rec: dict[str, Any], splits: bool) -> str:
    """The checksums of a record in a message (12 hex digits each; run.json holds them whole)."""
    out = f"data checksum {rec['data_sha256'][:12]} (index {str(rec.get('index_sha256'))[:12]}"
    return out + (f", splits {list(rec.get('splits') or {})})" if splits else ")")


def check_run_inputs(run_dir: str | Path, now: dict[str, Any], data_path: str | Path, *, resuming: bool,
                     resume_from: str | Path | None, allow: bool, flag: str) -> tuple[bool, str | None]:
    """Before a training command writes anything: is ``--data`` (checksums ``now``) the run's data?

    Returns ``(trained, note)``: whether the invocation continues trained state (then the data
    must match), and a line to print (data changed and ``allow``; an index that changed outside
    the frames read; a record older than these checksums), or None. Refuses a fresh start in a
    folder that already trained (the Trainer's own check, made early so that nothing is written
    first) and other data on resume without ``allow`` (:class:`DataChangedError`).
    """
    run_dir = Path(run_dir)
    if not resuming:
        check_fresh_run_dir(run_dir)
        return False, None
    trained = resume_from is not None or holds_training_run(run_dir)
    record = run_dir / RUN_RECORD
    if not trained or not record.is_file():
        return trained, None
    saved = recorded_inputs(run_dir)
    if saved is None or saved.get("method") != now.get("method"):
        return trained, (f"{record}: records no data checksums of this kind (an older occtens wrote it); "
                         f"recording those of {data_path} now")
    if saved["data_sha256"] == now["data_sha256"]:
        if saved.get("index_sha256") != now["index_sha256"]:
            return trained, (f"{data_path}: the index changed since the run's last invocation (index checksum "
                             f"{str(saved.get('index_sha256'))[:12]} -> {now['index_sha256'][:12]}) but not the "
                             "frames the run reads; continuing")
        return trained, None
    splits = list(saved.get("splits") or {}) != list(now.get("splits") or {})
    detail = f"the run trained on {_short(saved, splits)}, --data {data_path} has {_short(now, splits)}"
    if not allow:
        raise DataChangedError(f"{record}: --data is not the data this run trained on ({detail}); resume with "
                               f"the run's own data, or pass {flag} to continue on the new data")
    return trained, f"{flag}: {detail}; continuing on the new data"
