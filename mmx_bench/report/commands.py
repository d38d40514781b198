"""The report subcommands (``mmx-bench table2``, ``fitness``, ``drive`` ...): which MLflow runs each one
reads, and the function that writes it. Every report is built from MLflow alone (plus the dataset's
manifest), into ``results/<tag>/``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mmx_bench.config import default_data_dir, profile_tag
from mmx_bench.sensors import FAILURE_CASES

if TYPE_CHECKING:  # the writers import their heavy modules only when they run
    from mmx_bench.data.format import Dataset
    from mmx_bench.report.tables import RunIndex

Writer = Callable[["RunIndex", Path, str, "Dataset"], list[Path]]  # (runs, out folder, tag, dataset) -> files


@dataclass(frozen=True)
class Report:
    kinds: tuple[str, ...]  # the mmx.kind of the runs it reads (ablation and check runs only by their reports)
    write: Writer
    needs: str  # its make target's prerequisites (experiments/matrix.mk): what must be trained first
    help: str  # `make help`'s line


def _stages(names: str) -> str:
    """The final checkpoints of ``names`` (stages or make variables holding stages) on every seed."""
    return f"$(call stages_for,{names})"


def _per_network(folder: str, var: str) -> str:
    """One JSON per network of ``$(var)`` and seed, under ``$(RUNS)/seed<S>/<folder>/``."""
    return f"$(foreach s,$(SEEDS),$(foreach n,$({var}),$(RUNS)/seed$(s)/{folder}/$(n).json))"


def _tables(which: str) -> Writer:
    def write(idx: RunIndex, out: Path, tag: str, ds: Dataset) -> list[Path]:
        from mmx_bench.report import tables

        return tables.TABLES[which](idx, out, tag, ds.fingerprint)
    return write


def _figures(idx: RunIndex, out: Path, tag: str, ds: Dataset) -> list[Path]:
    from mmx_bench.report import figures

    return figures.figures(idx, out)


def _ablations(idx: RunIndex, out: Path, tag: str, ds: Dataset) -> list[Path]:
    from mmx_bench.report import ablations

    return ablations.ablation_tables(idx, out, tag, ds.fingerprint) + ablations.fig8(idx, out)


def _precision(idx: RunIndex, out: Path, tag: str, ds: Dataset) -> list[Path]:
    from mmx_bench.report import precision

    return precision.precision_table(idx, out, tag, ds.fingerprint)


def _fitness(idx: RunIndex, out: Path, tag: str, ds: Dataset) -> list[Path]:
    from mmx_bench.report import fitness

    return fitness.fitness_table(idx, ds, out, tag)


def _diagnosis(idx: RunIndex, out: Path, tag: str, ds: Dataset) -> list[Path]:
    from mmx_bench.report import diagnosis

    return diagnosis.diagnosis_table(idx, out, tag, ds.fingerprint)


def _claims(idx: RunIndex, out: Path, tag: str, ds: Dataset) -> list[Path]:
    from mmx_bench.report import claims

    return claims.claims_table(idx, out, tag, ds.fingerprint)


def _drive(idx: RunIndex, out: Path, tag: str, ds: Dataset) -> list[Path]:
    from mmx_bench.drive.run import simulated_config
    from mmx_bench.report import drive
    from mmx_bench.sim.generate import split_maps

    maps = split_maps(simulated_config(ds), "test")
    return drive.drive_table(idx, out, tag, ds.fingerprint, lambda m: maps[m][0])


def _robustness(idx: RunIndex, out: Path, tag: str, ds: Dataset) -> list[Path]:
    from mmx_bench.report import robustness

    return robustness.robustness_table(idx, out, tag, ds.fingerprint)


def _page(idx: RunIndex, out: Path, tag: str, ds: Dataset) -> list[Path]:
    from mmx_bench.report import page

    return page.report_page(idx, out, tag, ds)


_S21 = " ".join(f"s21_case{c}" for c in FAILURE_CASES)  # step 2.1: one network per failure case
_CHECKS = "$(foreach s,$(CHECK_SEEDS),$(foreach st,$(CHECK_STAGES),$(RUNS)/seed$(s)/$(st).pt))"

REPORTS: dict[str, Report] = {
    "table1": Report(("train",), _tables("table1"), _stages("s22"),
                     "Table I (main gate accuracy) -> results/PROFILE/table1.*"),
    "table2": Report(("train",), _tables("table2"), _stages("s3 s3_top2 baseline netgated sensor_dropout"),
                     "Table II (MSE per failure case) -> results/PROFILE/table2.*"),
    "table3": Report(("train",), _tables("table3"),
                     _stages("lidar_only single_camera three_cameras baseline netgated sensor_dropout s13 s3 s3_top2"),
                     "Table III (MSE and FLOPs) -> results/PROFILE/table3.*"),
    "figures": Report(("train",), _figures, _stages(f"s11 s13 {_S21} s3"), "Fig. 5-7 -> results/PROFILE/figures/"),
    "table-ablations": Report(("train", "ablation"), _ablations, _stages(f"$(ABLATIONS_STAGES) s11 {_S21} s22 s3"),
                              "the ablations' table -> results/PROFILE/ablations.* and figures/fig8_*"),
    "table-precision": Report(("train", "ablation"), _precision, _stages("baseline baseline_fp32"),
                              "the profile's precision and layout vs fp32 + contiguous, test MSE over SEEDS "
                              "-> results/PROFILE/precision.*"),
    "walltime": Report(("train", "ablation", "diagnosis"), _tables("walltime"),
                       "$(DATASET) | $(STAMP)",
                       "per-stage wall time of every finished stage run, from MLflow -> results/PROFILE/walltime.*"),
    "fitness": Report(("train", "ablation", "diagnosis"), _fitness, f"{_stages('$(FITNESS_STAGES)')} {_CHECKS}",
                      "is the data fit for the comparison? reference networks only -> results/PROFILE/fitness.*"),
    "diagnose": Report(("train", "diagnosis"), _diagnosis, _stages("$(DIAGNOSIS_STAGES) lidar_only s12 s13"),
                       "fixed windows, teacher crop, MMEN with forced routes -> results/PROFILE/diagnosis.*"),
    "claims": Report(("train", "ablation", "drive"), _claims,
                     f"{_stages('$(MATRIX_STAGES) $(ABLATIONS_STAGES)')} "
                     f"$(if $(SIMULATED),{_per_network('drive', 'DRIVE_NETWORKS')})",
                     "each of the paper's claims, judged over SEEDS -> results/PROFILE/claims.*"),
    "drive": Report(("train", "drive"), _drive, _per_network("drive", "DRIVE_NETWORKS"),
                    "closed-loop driving under sensor failures, every network -> results/PROFILE/drive.*"),
    "robustness": Report(("robustness",), _robustness, _per_network("robustness", "ROBUSTNESS_NETWORKS"),
                         "every network under corruptions at severities 1-5 -> results/PROFILE/robustness.*"),
    # last: it collects what the others wrote, so it is made after them (make report does not rebuild them)
    "report": Report(("train",), _page, "$(DATASET) | $(STAMP)",
                     "every report and figure built so far on one self-contained page -> results/PROFILE/report.html"),
}


def make_rules() -> list[str]:
    """A make target per report (``make table2`` ...): its prerequisites, then the report command."""
    lines = []
    for which, r in REPORTS.items():
        lines += [f"{which}: {r.needs} ## {r.help}", f"\t$(call TABLE_CMD,{which})", ""]
    return lines


def is_current(profile: str, kinds: tuple[str, ...]) -> Callable[[Any], bool]:
    """Accepts a drive run made with the profile's present drive settings, a robustness run of the present
    corruptions, and every other run. Older ones stay in MLflow, but no report mixes them in, and, since
    ``load_runs`` filters before it picks the newest run per network and seed, none hides a current one."""
    want: dict[str, tuple[str, str]] = {}
    if "drive" in kinds:
        from mmx_bench.config import load_profile
        from mmx_bench.drive.run import drive_digest

        want["drive"] = ("mmx.drive", drive_digest(load_profile(profile).drive))
    if "robustness" in kinds:
        from mmx_bench.robust.corruptions import digest

        want["robustness"] = ("mmx.robustness", digest())

    def keep(run: Any) -> bool:
        tag, value = want.get(run.data.tags.get("mmx.kind", ""), ("", ""))
        return not tag or run.data.tags.get(tag) == value

    return keep


def write_report(which: str, profile: str, data: Path | None, seeds: list[int] | None,
                 out_root: Path) -> list[Path]:
    """Build report ``which`` of ``profile`` (on ``data``, default the profile's dataset) from MLflow into
    ``out_root / <tag>``; returns the files written."""
    from mmx_bench.data.format import open_dataset
    from mmx_bench.report import tables

    report = REPORTS[which]
    ds = open_dataset(data if data is not None else default_data_dir(profile))
    tag = profile_tag(profile, data)
    out = out_root / tag
    check_writable(out)
    idx = tables.load_runs(profile, tag, ds.fingerprint, seeds, kinds=report.kinds,
                           keep=is_current(profile, report.kinds))
    return report.write(idx, out, tag, ds)


def check_writable(folder: Path) -> None:
    """Refuse, before any work, a results folder that cannot be created or written: try it."""
    import tempfile

    from mmx_bench.config import ConfigError

    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".write-probe-"):
            pass
    except OSError as e:
        raise ConfigError(f"results folder {folder}: cannot be written ({e.strerror}); set MMX_RESULTS_DIR to a "
                          "folder you can write") from None
