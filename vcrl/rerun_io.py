"""Rerun sinks: where a run's images, states and metrics stream to.

A sink is named on the command line as ``save:PATH`` (an .rrd file, written atomically),
``spawn`` (start a viewer), ``connect`` or ``connect:URL`` (a running viewer, default
``rerun+http://127.0.0.1:9876/proxy``), or ``none``. A bare path ending in ``.rrd`` means
``save:PATH``.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vcrl.checkpoints import RunError

SINK_HELP = "save:PATH (.rrd file), spawn, connect[:URL] or none"


@dataclass(frozen=True)
class RerunSink:
    kind: str  # "save" | "spawn" | "connect" | "none"
    target: str | None = None


def parse_sink(spec: str | None) -> RerunSink:
    """Parse a sink spec (see module docstring); raises RunError (a ValueError) naming the spec."""
    if spec is None or spec.strip().lower() in ("", "none", "off"):
        return RerunSink("none")
    spec = spec.strip()
    if spec == "spawn":
        return RerunSink("spawn")
    if spec == "connect":
        return RerunSink("connect")
    for kind in ("save", "connect"):
        if spec.startswith(kind + ":") and len(spec) > len(kind) + 1:
            return RerunSink(kind, spec[len(kind) + 1 :])
    if spec.endswith(".rrd"):
        return RerunSink("save", spec)
    raise RunError(f"unknown Rerun sink {spec!r}: use {SINK_HELP}")


@contextlib.contextmanager
def open_recording(sink: RerunSink, application_id: str = "vcrl") -> Iterator[object | None]:
    """A Rerun ``RecordingStream`` for ``sink`` (None for 'none'); saved files appear atomically."""
    if sink.kind == "none":
        yield None
        return
    import rerun as rr

    rec = rr.RecordingStream(application_id)
    tmp = None
    if sink.kind == "save":
        final = Path(sink.target)
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.with_name(f".{final.name}.partial-{os.getpid()}.rrd")
        rec.save(str(tmp))
    elif sink.kind == "spawn":
        rec.spawn()
    else:
        rec.connect_grpc(sink.target) if sink.target else rec.connect_grpc()
    try:
        yield rec
        rec.flush()
        rec.disconnect()
        if tmp is not None:
            os.replace(tmp, sink.target)
    finally:
        if tmp is not None and tmp.exists():
            tmp.unlink()


def log_state(rec, prefix: str, state_row: np.ndarray) -> None:
    """Log one 32-entry numeric observation as named scalar groups under ``prefix/state``."""
    import rerun as rr

    from vcrl.state_layout import STATE_LAYOUT

    for name, part in STATE_LAYOUT.items():
        rec.log(f"{prefix}/state/{name}", rr.Scalars(np.asarray(state_row[part], dtype=np.float64)))
