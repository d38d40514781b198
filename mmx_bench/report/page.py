"""``make report``: every report of a results folder on one self-contained HTML page.

The page is made of what the other reports wrote (their Markdown, already built from MLflow) and the
figures, embedded as data URIs so that the file opens anywhere without network access. It is logged as
the artifact of a run with ``mmx.kind = report``, which the MLflow UI previews.
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

from mmx_bench import tracking
from mmx_bench.data.format import Dataset
from mmx_bench.io import atomic_write_text
from mmx_bench.report.tables import IncompleteTable, RunIndex, load_runs

# The sections in reading order, the paper's tables first, then what the suite adds: each a Markdown file of
# the results folder (``../<name>``: of the whole results tree, shared by the profiles) and the make target
# that writes it.
SECTIONS = (("table1", "table1"), ("table2", "table2"), ("table3", "table3"), ("../flops", "flops"),
            ("fitness", "fitness"), ("diagnosis", "diagnose"), ("claims", "claims"), ("drive", "drive"),
            ("robustness", "robustness"), ("ablations", "table-ablations"), ("precision", "table-precision"),
            ("walltime", "walltime"), ("../bench", "bench"))
PAGE = "report.html"
KINDS = ("train", "ablation", "diagnosis", "drive", "robustness")  # the runs the reports are made of

_STYLE = """
body { font-family: system-ui, sans-serif; max-width: 70rem; margin: 2rem auto; padding: 0 1rem; line-height: 1.45; }
table { border-collapse: collapse; margin: 0.8rem 0; font-size: 0.92rem; }
th, td { border: 1px solid #ccc; padding: 0.2rem 0.5rem; }
th { background: #f2f2f2; }
code { background: #f5f5f5; padding: 0 0.2rem; }
figure { margin: 1.2rem 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
nav a { margin-right: 0.8rem; } section { border-top: 2px solid #444; margin-top: 2rem; }
"""


def _markdown_html(text: str) -> str:
    import markdown

    return markdown.markdown(text, extensions=["tables", "fenced_code"], output_format="html")


def _figure(png: Path) -> str:
    data = base64.b64encode(png.read_bytes()).decode("ascii")
    name = html.escape(png.name)
    return (f'<figure id="fig-{html.escape(png.stem)}"><img alt="{name}" src="data:image/png;base64,{data}">'
            f"<figcaption><code>{name}</code></figcaption></figure>")


def report_runs(idx: RunIndex, tag: str, fingerprint: str) -> list:
    """The runs each report reads (per kind, the latest per network and seed, of the present drive settings
    and corruptions) on the seeds of ``idx``: the page's provenance."""
    from mmx_bench.report.commands import is_current

    seeds = sorted({s for _, s in idx.runs})
    runs = []
    for kind in KINDS:  # one kind at a time: a robustness run shares its (network, seed) with a training run
        runs += load_runs(idx.profile, tag, fingerprint, seeds, kinds=(kind,),
                          keep=is_current(idx.profile, (kind,))).runs.values()
    return runs


def _provenance(runs: list, tag: str, ds: Dataset) -> str:
    seeds = sorted({r.data.tags.get("mmx.seed", "?") for r in runs})
    commits = sorted({tracking.run_commit(r) for r in runs})
    kinds = sorted({r.data.tags.get("mmx.kind", "?") for r in runs})
    frames = ", ".join(f"{split} {n}" for split, n in ds.frames.items())
    return (f"<p>Profile <code>{html.escape(tag)}</code>, dataset <code>{ds.fingerprint}</code> "
            f"({html.escape(str(ds.path))}; frames: {frames}), seeds {', '.join(seeds)}; "
            f"{len(runs)} MLflow runs of kinds {', '.join(kinds)} from commit(s) {', '.join(commits)}. "
            "Each table below was built from MLflow runs by the make target in its title, and its own provenance "
            "line names the commits of the runs it read; FLOPs and the benchmark are shared by every profile.</p>")


def page_html(runs: list, out: Path, tag: str, ds: Dataset) -> tuple[str, list[str]]:
    """The page's HTML and the make targets of the sections it has no file for (reports not built yet)."""
    present, missing = [], []
    for name, target in SECTIONS:
        md = (out / f"{name}.md").resolve()
        if md.is_file():
            present.append((Path(name).name, md))
        else:
            missing.append(target)
    nav = " ".join(f'<a href="#{n}">{n}</a>' for n, _ in present)
    figures = sorted((out / "figures").glob("*.png"))
    if figures:
        nav += ' <a href="#figures">figures</a>'
    body = [f"<h1>mmx-bench report: <code>{html.escape(tag)}</code></h1>", _provenance(runs, tag, ds),
            f"<nav>{nav}</nav>"]
    if missing:
        body.append("<p><strong>Not built yet:</strong> " + ", ".join(f"<code>make {t}</code>" for t in missing)
                    + ".</p>")
    for name, md in present:
        text = md.read_text(encoding="utf-8", errors="replace")
        body.append(f'<section id="{name}">{_markdown_html(text)}</section>')
    if figures:
        body.append('<section id="figures"><h1>Figures</h1>' + "".join(_figure(p) for p in figures) + "</section>")
    page = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>mmx-bench report {html.escape(tag)}</title><style>{_STYLE}</style></head>\n<body>\n"
            + "\n".join(body) + "\n</body></html>\n")
    return page, missing


def report_page(idx: RunIndex, out: Path, tag: str, ds: Dataset) -> list[Path]:
    """Write ``out/report.html`` and log it as the artifact of an ``mmx.kind = report`` run, in the
    experiment of the runs it reports (``idx``: the training runs, whose seeds the page covers)."""
    if not idx.runs:
        raise IncompleteTable(f"report of {tag}: no finished runs in MLflow for dataset {ds.fingerprint[:12]}; "
                              "train the matrix first (make matrix)")
    page, missing = page_html(report_runs(idx, tag, ds.fingerprint), out, tag, ds)
    path = out / PAGE
    atomic_write_text(path, page)
    tracking.log_finished_run(
        tracking.experiment_name(idx.profile), "report",
        tracking.run_tags("report", "report", "report", tag, dataset=ds.fingerprint),
        params={"sections": len(SECTIONS) - len(missing), "not_built": " ".join(missing) or "-"},
        artifacts=(path,), dataset=ds)
    return [path]
