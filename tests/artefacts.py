"""What a run directory holds, as names and numbers, for comparing two runs (a change that does not mean
to change what a run writes must leave every artefact the same).

``artefacts(run)`` maps each file's path to its numbers: every number of a JSON, CSV or Markdown
file, in order, without what legitimately differs between two runs of the same code (durations,
dates, package versions, absolute paths). Binary files (checkpoints, snapshots, datasets, figures,
recordings) count by name only: their bytes carry timestamps and the numbers they hold are scored
into the text files.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

TEXT_SUFFIXES = {".json", ".csv", ".md"}
VOLATILE_KEYS = {
    "seconds",
    "time",
    "started",
    "finished",
    "created",
    "elapsed_s",
    "wall_s",
    "versions",
    "vcrl_version",
    "hostname",
    "pid",
    "path",
    "run",
    "directory",
    "encoder",
    "cache",
    "timings",
    "source",  # the commit of the code that made it
    "provenance",
    "trained_by",
}
_TIMESTAMP = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d")
_NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def _skip(path: Path, run: Path) -> bool:
    parts = path.relative_to(run).parts
    return "logs" in parts or path.name.startswith(".") or path.name == "cache.json"


def _json_numbers(value, out: list) -> None:
    if isinstance(value, dict):
        for key in sorted(value):
            if key not in VOLATILE_KEYS and not key.endswith("_seconds"):
                _json_numbers(value[key], out)
    elif isinstance(value, list):
        for item in value:
            _json_numbers(item, out)
    elif isinstance(value, bool) or value is None:
        out.append(value)
    elif isinstance(value, (int, float)):
        out.append(float(value))
    elif isinstance(value, str) and "/" not in value and not _TIMESTAMP.match(value):
        out.append(value)


def _text_numbers(text: str, run: Path) -> list:
    text = text.replace(str(run), "RUN").replace(run.name, "RUN")
    lines = [
        line
        for line in text.splitlines()
        if not re.search(
            r"\b(seconds|min|versions?|time|timings|torch|sapien|lightning|numpy|gymnasium|rerun-sdk|"
            r"stable-baselines3|vcrl \d)\b| s \||\d s\b|\| (finished|total) \|",
            line,
            re.IGNORECASE,
        )
    ]
    return [float(x) for x in _NUMBER.findall("\n".join(lines))]


def artefacts(run: str | Path) -> dict[str, list | None]:
    """{relative path: its numbers (None for a binary file)} for every file of ``run``."""
    run = Path(run)
    out = {}
    for path in sorted(p for p in run.rglob("*") if p.is_file() and not _skip(p, run)):
        name = str(path.relative_to(run))
        if path.suffix == ".json":
            numbers: list = []
            _json_numbers(json.loads(path.read_text()), numbers)
            out[name] = numbers
        elif path.suffix in TEXT_SUFFIXES:
            out[name] = _text_numbers(path.read_text(), run)
        else:
            out[name] = None
    return out


def differences(a: dict, b: dict, rel: float = 1e-6) -> list[str]:
    """What differs between two ``artefacts`` maps: missing files, then files whose numbers differ."""
    problems = [f"only in the first run: {n}" for n in sorted(set(a) - set(b))]
    problems += [f"only in the second run: {n}" for n in sorted(set(b) - set(a))]
    for name in sorted(set(a) & set(b)):
        x, y = a[name], b[name]
        if x is None or y is None:
            continue
        if len(x) != len(y):
            problems.append(f"{name}: {len(x)} values vs {len(y)}")
            continue
        for i, (u, v) in enumerate(zip(x, y)):
            same = (
                (u == v)
                if not (isinstance(u, float) and isinstance(v, float))
                else math.isclose(u, v, rel_tol=rel, abs_tol=1e-9) or (math.isnan(u) and math.isnan(v))
            )
            if not same:
                problems.append(f"{name}: value {i} is {u!r} vs {v!r}")
                break
    return problems


def machine() -> dict:
    """What decides a run's floating-point numbers beside the code: the processor and the numeric libraries."""
    import platform
    from importlib import metadata

    info = Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").is_file() else []
    model = next(
        (line.split(":", 1)[1].strip() for line in info if line.startswith("model name")), platform.processor()
    )
    flags = set(next((line.split(":", 1)[1].split() for line in info if line.startswith("flags")), []))
    kernels = sorted(
        flags & {"avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile", "fma"}
    )  # what picks the kernels
    return {"cpu": model, "cpu_flags": kernels, "cores": os.cpu_count()} | {
        name: metadata.version(name) for name in ("torch", "openvino", "numpy", "sapien")
    }


if __name__ == "__main__":  # python -m tests.artefacts RUN > tests/golden/smoke_artefacts.json
    import sys

    files = artefacts(sys.argv[1])
    lines = [f"  {json.dumps(name)}: {json.dumps(values)}" for name, values in files.items()]
    print('{"machine": ' + json.dumps(machine(), sort_keys=True) + ',\n "artefacts": {\n' + ",\n".join(lines) + "\n}}")
