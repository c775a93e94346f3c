"""The run report: ``report.md`` and a self-contained ``report.html`` (plots embedded).

Built only from what the stages wrote into the run directory, so ``vcrl report RUN`` can
rebuild it at any time. Sections appear for the stages that ran; the configuration, the
timings and the package versions come from ``pipeline.json``.
"""

from __future__ import annotations

import base64
import html
import mimetypes
from pathlib import Path
from xml.etree import ElementTree

import markdown
from markdown.extensions import Extension
from markdown.treeprocessors import Treeprocessor

from vcrl.checkpoints import RunError, atomic_path, read_json, read_manifest, read_manifest_if_any
from vcrl.cl_metrics import POSITION_COLUMNS, forgetting_summary
from vcrl.run_dir import (
    CL_METRICS,
    PIPELINE_MANIFEST,
    RECORDING,
    SWEEP_MANIFEST,
    RunDir,
)
from vcrl.scales import Scale
from vcrl.stages import FINISHED, NEW, Estimate, StageContext


def _table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _image(run: Path, relative: str, caption: str) -> str | None:
    return f"![{caption}]({relative})" if (run / relative).is_file() else None


def _nested(text: str) -> str:
    """A stage's markdown file inside the report: its title dropped, its headings one level down."""
    lines = text.strip().splitlines()
    if lines and lines[0].startswith("# "):
        lines = lines[1:]
    return "\n".join("#" + line if line.startswith("#") else line for line in lines).strip()


def _cl_metrics_section(run: Path) -> list[str]:
    """The continual-learning metrics of RUN/eval/cl_metrics.json (vcrl.cl_metrics), with their heat maps."""
    from vcrl.learners import learner_order

    path = RunDir(run).eval / CL_METRICS
    if not path.is_file():
        return []
    metrics = read_json(path, f"run `vcrl eval --run {run}` again")

    def number(value):
        return "–" if value is None or value != value else f"{value:+.4f}"

    def spread(m, name, fmt):
        """The metric over every seed, ± its standard deviation over the seeds where there are several."""
        value = m.get(name)
        if value is None or value != value:
            return "–"
        over = (m.get("over_seeds") or {}).get(name)
        return fmt(value) + (f" ± {over['std']:.4f}" if over and len(m["over_seeds"]["seeds"]) > 1 else "")

    parts = ["## Continual-learning metrics (as Continual World defines them)"]
    if metrics.get("srl"):
        first = next(iter(metrics["srl"].values()))
        parts.append(
            f"SRL learners over {' → '.join(first['tasks'])}, on the probe error of the normalised state (lower is "
            "better): the average over every task after the last, the forgetting (error at the end of the "
            "sequence minus at the end of the task's own phase; positive: forgotten) and the forward transfer "
            "against the oracle (each task's encoder trained alone) from the areas under the probe curves of each "
            "task's own phase: the fraction of the oracle's area the learner's is below it (positive: the earlier "
            "tasks helped). "
            "Matrices: `eval/cl_srl_LEARNER.csv`, `eval/cl_metrics.json`."
        )
        kept = (read_manifest_if_any(RunDir(run).encode) or {}).get("kept", {})

        rows = [
            [
                learner,
                str(m["seeds"]),
                spread(m, "average_performance", lambda v: f"{v:.4f}"),
                ", ".join(number(f) for f in m["forgetting"]),
                spread(m, "mean_forgetting", number),
                spread(m, "mean_forward_transfer", number),
                spread(m["refit"], "mean_forgetting", number) if m.get("refit") else "–",
                _kept(kept.get(learner)),
            ]
            for learner, m in sorted(metrics["srl"].items(), key=lambda item: learner_order(item[0]))
        ]
        header = ["learner", "seeds", "average error", "forgetting per task", "mean forgetting", "forward transfer"]
        parts.append(_table(header + ["mean forgetting, refitted probe", "what it keeps"], rows))
        parts.append(
            "The refitted probe's forgetting: each earlier task's error read from the final encoder by a probe fitted "
            "anew with its own probe's budget, minus the frozen probe's at the end of the task's phase: where it "
            "stays near 0 while the frozen probe's grows, the latent moved but kept what it holds of the task "
            "(`encode/LEARNER-seedS/refit_errors.json`)."
        )
        parts.append(
            "Mean over the seeds' matrices, ± the standard deviation of the seeds' own metrics. What each keeps to go "
            "on learning (`encode/manifest.json`): the weights that encode, the protection of the earlier tasks "
            "(EWC's Fisher and anchor, SI's importance and anchor, CSRL's stored hypernetwork outputs) and stored "
            "training points (replay, multitask)."
        )
        parts.append(_image(run, "eval/cl_srl.png", "SRL probe error after each task, on each task") or "")
        parts.append(_image(run, "eval/cl_srl_curves.png", "every task's probe error through the sequence") or "")
    hypernetwork = metrics.get("hypernetwork") or {}
    for key, what in (
        ("success", "success rate (higher is better)"),
        ("distance", "mean distance in m (lower is better)"),
    ):
        fits = hypernetwork.get(key) or {}
        if not fits:
            continue
        first = next(iter(fits.values()))
        parts.append(
            f"Agent hypernetworks over {' → '.join(first['tasks'])}, on the regenerated agents' {what}: after each "
            "task of the fit, every task's agent so far, averaged over the hypernetwork seeds. No forward transfer: "
            "the only reference is the agent the hypernetwork regenerates, so it would measure how faithfully it "
            "regenerates (the ratio tables above show that). `-noreg`: fitted without the regulariser. "
            + (
                "`-distill...`: a policy network distilled from the same agents task after task (`vcrl hyperfit "
                "--learner`), scored in the same way. "
                if any(m.get("learner", "hypernetwork") != "hypernetwork" for m in fits.values())
                else ""
            )
            + "Mean over the seeds' matrices, ± the standard deviation of the seeds' own metrics. "
            f"Matrices: `eval/cl_hyperfit_INPUT_{key}.csv`."
        )
        rows = [
            [
                name,
                str(m["seeds"]),
                spread(m, "average_performance", lambda v: f"{v:.3f}"),
                ", ".join(number(f) for f in m["forgetting"]),
                spread(m, "mean_forgetting", number),
            ]
            for name, m in fits.items()
        ]
        parts.append(_table(["fit", "seeds", "average", "forgetting per task", "mean forgetting"], rows))
        parts.append(_image(run, f"eval/cl_hyperfit_{key}.png", f"regenerated agents' {key} after each task") or "")
    parts += _sequence_section(run, metrics)
    return parts


def _sequence_section(run: Path, metrics: dict) -> list[str]:
    """One agent through the sequence per method (``vcrl ppo --sequence``) beside the agent hypernetworks."""
    from vcrl.cl_metrics import sequence_table

    success = (metrics.get("sequence") or {}).get("success") or {}
    if not success:
        return []
    first = next(iter(success.values()))
    return [
        "### Continual RL: one agent through the sequence, beside the agent hypernetworks",
        f"One PPO agent learns {' → '.join(first['tasks'])} in turn, the task's position given as a one-hot input "
        f"(Continual World's setting), protected by each method ({_methods_described(success)}). Every snapshot "
        "is scored on every task (100 episodes by default): the average over "
        "every task after the last, the forgetting (at the end of the task's own training minus at the end; "
        "positive: forgotten; for distances the other way round) and the forward transfer from the areas under "
        "each task's own training curve against the single-task agents of `ppo/` (positive: the earlier tasks "
        "helped). Mean ± std over the seeds. The hypernetwork rows regenerate one agent per task (the study's "
        "setting, no forward transfer). Table: `eval/cl_sequence.md`; matrices: `eval/cl_sequence_*.csv`.",
        sequence_table(metrics),
        _image(run, "eval/cl_sequence_curves.png", "each task's success through the sequence, per method") or "",
        _image(run, "eval/cl_sequence_success.png", "success after each task, on each task") or "",
    ]


def _methods_described(entries: dict) -> str:
    """``finetune: no protection; l2: ...``: each method of the table's rows, in its order, with its summary."""
    from vcrl.methods import method_class, method_order

    names = sorted({entry["method"] for entry in entries.values()}, key=method_order)
    described = []
    for name in names:
        try:
            described.append(f"{name}: {method_class(name).summary}")
        except RunError:  # a method of another vcrl's run, not registered here
            described.append(name)
    return "; ".join(described)


def _kept(entry: dict | None) -> str:
    """``1.4 M weights + 0.7 M protection, 600 points: 5.8 MB``-like, from an encode manifest's ``kept``."""
    if not entry:
        return "–"
    text = f"{entry['parameters'] / 1e6:.2f} M weights"
    if entry["protection"]:
        text += f" + {entry['protection'] / 1e6:.2f} M protection"
    if entry["stored_points"]:
        text += f", {entry['stored_points']:,} points"
    return text + f": {entry['bytes'] / 1e6:.1f} MB"


def report_markdown(run: str | Path) -> str:
    """The report of ``run`` as markdown (images as paths relative to the run directory)."""
    run = Path(run)
    names = [n for n in (PIPELINE_MANIFEST, SWEEP_MANIFEST) if (run / n).is_file()]
    if not names:
        raise RunError(
            f"{run} has neither {PIPELINE_MANIFEST} nor {SWEEP_MANIFEST}: it was not made by `vcrl run` or "
            f"`vcrl sweep` (run `vcrl run --run {run}` first)"
        )
    pipeline = read_manifest(run, names[0])
    scale = pipeline["config"]
    parts = [
        f"# vcrl {'sweep' if pipeline['stage'] == 'sweep' else 'run'} report: {run.name}",
        (
            f"Scale **{pipeline['scale']}**: {scale['description']}. Device: {pipeline.get('device', 'cpu')}; "
            f"vcrl {pipeline['vcrl_version']}."
        ),
    ]
    if pipeline["stage"] == "sweep":
        jobs = pipeline["jobs"]
        parts.append(
            f"{len(jobs)} jobs on the {pipeline.get('executor', 'local')} executor "
            f"({sum(j['attempts'] > 1 for j in jobs.values())} of them retried); the timings below are summed "
            "over each stage's jobs, which ran side by side. Every job's status: `sweep.json`."
        )

    parts.append("## Results: PPO agents (thesis 5.1)")
    table = RunDir(run).ppo_eval_dir / "table.md"
    if table.is_file():
        parts.append(
            "Mean distance over the episode (lower is better), final snapshot, mean ± std over seeds; "
            "the random agent is the floor and the thesis column is the study's value at full scale."
        )
        parts.append(table.read_text().strip())
    parts.append(_image(run, "eval/ppo/learning_curves.png", "learning curves") or "")

    comparison = [p for p in ("eval/comparison.md", "eval/ratios.md") if (run / p).is_file()]
    if comparison or (RunDir(run).eval / "comparison.png").is_file():
        parts.append("## Results: hypernetwork continual RL (thesis 5.3, Tables 5.1 and 5.2)")
        for p in comparison:
            parts.append(_nested((run / p).read_text()))
        parts.append(_image(run, "eval/comparison.png", "baseline vs hypernetwork vs random") or "")

    summary = forgetting_summary(run)
    if summary:
        parts.append("## Results: continual state representation learning (thesis 5.2)")
        last = summary[0]["last_task"]
        parts.append(
            "Ground-truth probe error on the first task's validation data, at the end of its own training and "
            f"after {last}: the mean absolute error over the 32 normalised state entries (each in [-1, 1]), then "
            "the mean absolute error of the end-effector, target and object positions in cm (its own phase → "
            f"after {last}). The oracle is frozen after its task; CSRL should stay close to it while the "
            "forgetting model drifts. Last row: always predicting the training data's mean state."
        )
        reference = (read_manifest_if_any(RunDir(run).encode) or {}).get("probe_reference", {})
        first_reference = reference.get(summary[0]["task"])
        if isinstance(first_reference, (int, float)):  # a manifest that holds normalised errors only
            first_reference = {"mean_abs_error": first_reference}

        def cm(value):
            return "–" if value is None else f"{100 * value:.1f}"

        table = [
            [
                s["learner"],
                s["task"],
                f"{s['after_own']:.4f}",
                f"{s['after_sequence']:.4f}",
                f"{s['increase']:+.4f}",
                *(f"{cm(s['positions_own'][c])} → {cm(s['positions_after'][c])}" for c in POSITION_COLUMNS),
            ]
            for s in summary
        ]
        if first_reference:
            table.append(
                [
                    "predicting the mean state",
                    summary[0]["task"],
                    f"{first_reference['mean_abs_error']:.4f}",
                    "",
                    "",
                    *(cm(first_reference.get(c)) for c in POSITION_COLUMNS),
                ]
            )
        parts.append(
            _table(
                [
                    "learner",
                    "task",
                    "normalised error after its own phase",
                    f"after {last}",
                    "increase",
                    *(f"{name} position (cm)" for name in POSITION_COLUMNS.values()),
                ],
                table,
            )
        )
        if reference:

            def normalised(e):
                return e if isinstance(e, (int, float)) else e["mean_abs_error"]

            parts.append(
                "For scale: always predicting the training data's mean state gives "
                + ", ".join(f"{normalised(e):.4f} on {t}" for t, e in reference.items())
                + " (normalised; per entry group in its unit: the dashed lines below)."
            )
        parts.append(_image(run, "encode/forgetting.png", "probe errors through the task sequence") or "")

    parts += _cl_metrics_section(run)
    parts.append("## Configuration")

    def shown(value):
        if isinstance(value, list):
            return ", ".join(map(str, value))
        if isinstance(value, dict):  # a method's options: {method: {option: value}}
            return "; ".join(f"{k} {shown(v)}" for k, v in value.items()) or "none"
        return (
            f"{value:,}"
            if isinstance(value, int) and not isinstance(value, bool)
            else ("default" if value is None else value)
        )

    parts.append(
        _table(["setting", "value"], [[k, shown(v)] for k, v in scale.items() if k not in ("name", "description")])
    )
    parts.append("## Timings")
    # the report stage itself is still running while it writes this
    from vcrl.stages import stage_names

    recorded = pipeline.get("stages", {})
    order = [n for n in stage_names()[:-1] if n in recorded] + [n for n in recorded if n not in stage_names()]
    stages = {name: recorded[name] for name in order}  # a sweep's jobs beyond the stages (ppo-sequence) at the end
    parts.append(
        _table(
            ["stage", "status", "seconds"],
            [[k, v["status"], f"{v['seconds']:.0f}"] for k, v in stages.items()]
            + [["total", "", f"{sum(v['seconds'] for v in stages.values()):.0f}"]],
        )
    )
    if (run / RECORDING).is_file():
        parts.append("## Rerun recording")
        parts.append(
            f"`{run / RECORDING}` — open it with `rerun {run / RECORDING}`: camera frames beside the latents of "
            "one episode per task, probe errors, SRL losses, PPO rewards and learning curves."
        )
    parts.append("## Package versions")
    parts.append(_table(["package", "version"], sorted(pipeline.get("versions", {}).items())))
    return "\n\n".join(p for p in parts if p) + "\n"


class _EmbeddedImages(Treeprocessor):
    """Images become data URIs of their files in the run directory (a URL, or a file that is not there,
    keeps its address), and an image alone in its paragraph a ``<figure>`` captioned with its alt text."""

    def __init__(self, md: markdown.Markdown, directory: Path):
        super().__init__(md)
        self.directory = directory

    def run(self, root):
        for image in root.iter("img"):
            source = image.get("src", "")
            path = self.directory / source
            if source and ":" not in source.split("/")[0] and path.is_file():  # not a URL nor a data URI
                kind = mimetypes.guess_type(path.name)[0] or "image/png"
                image.set("src", f"data:{kind};base64,{base64.b64encode(path.read_bytes()).decode()}")
        for paragraph in root.iter("p"):
            if (
                len(paragraph) == 1
                and paragraph[0].tag == "img"
                and not (paragraph.text or "").strip()
                and not (paragraph[0].tail or "").strip()
            ):
                paragraph.tag = "figure"
                caption = paragraph[0].get("alt", "")
                if caption:
                    ElementTree.SubElement(paragraph, "figcaption").text = caption


class _ReportExtension(Extension):
    """Raw HTML in the markdown shows as text (a run name or description is never markup); images are embedded."""

    def __init__(self, run: Path):
        super().__init__()
        self.run_directory = run

    def extendMarkdown(self, md: markdown.Markdown) -> None:  # noqa: N802 (Python-Markdown's name)
        md.preprocessors.deregister("html_block")
        md.inlinePatterns.deregister("html")
        md.treeprocessors.register(
            _EmbeddedImages(md, self.run_directory), "vcrl_embedded_images", 15
        )  # after "inline"


def markdown_to_html(text: str, run: Path, title: str) -> str:
    """``text`` (markdown, images as paths relative to ``run``) as one self-contained HTML page, rendered by
    Python-Markdown with its tables extension."""
    body = markdown.markdown(text, extensions=["tables", _ReportExtension(Path(run))], output_format="html")
    style = (
        "body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}"
        "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}"
        "th{background:#f3f3f3}img{max-width:100%}figcaption{color:#666;font-size:90%}code{background:#f3f3f3}"
    )
    return (
        f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{style}</style></head><body>\n{body}\n</body></html>\n"
    )


def build_report(run: str | Path) -> tuple[Path, Path]:
    """Write RUN/report.md and RUN/report.html; returns their paths."""
    run_dir = RunDir(run)
    run, md_path, html_path = run_dir.path, run_dir.report_md, run_dir.report_html
    with run_dir.hold(md_path):
        text = report_markdown(run)
        with atomic_path(md_path) as tmp:
            tmp.write_text(text)
        with atomic_path(html_path) as tmp:
            tmp.write_text(markdown_to_html(text, run, f"vcrl report: {run.name}"))
    return md_path, html_path


class ReportStage:
    """``report``: report.md and report.html from what the run holds."""

    name = "report"

    def config(self, scale: Scale, device: str) -> None:
        return None

    def status(self, run: RunDir, config: None) -> str:
        return FINISHED if run.report_md.is_file() and run.report_html.is_file() else NEW

    def run(self, run: RunDir, config: None, ctx: StageContext) -> None:
        build_report(run.path)

    def estimate(self, config: None, scale: Scale, gpu: bool) -> Estimate:
        return Estimate(5.0, basis="a few seconds of plots and text")


STAGE = ReportStage()
