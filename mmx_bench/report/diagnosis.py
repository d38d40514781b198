"""What explains the results (``make diagnose``): ``<out>/diagnosis.{csv,md}`` from MLflow runs.

(a) the LiDAR expert + head on each fixed window, overall and per steering bin, next to
    ``lidar_only`` and the learned crop (``lidar_gating``);
(b) the crop toward the true turn side, and the mean of the five windows' predictions;
(c) s13 cropping where the s11 teacher points, and s12's agreement with the teacher;
(d) the trained MMEN with the route forced to each sensor, per case, and the gate's regret;
(e) in cases 3-5, how much of the LiDAR crop falls on the disabled columns;
(f) step 3 at the learning rate of steps 1 and 2 (``s3_lr``, 1e-3) against the paper's 1e-4 (``mmen``):
    step 3's head is new and must learn anew to read the experts' features and g_L; and step 3 with the
    camera experts' BatchNorm statistics kept from s21_case2 (``s3_bn``): MMEN trains each expert on the
    sub-batch routed to it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from mmx_bench.data.bins import STEER_BINS
from mmx_bench.io import markdown_table, write_all
from mmx_bench.report.tables import RunIndex, banner, csv_text, finish, provenance, stat
from mmx_bench.sensors import FAILURE_CASES, PARTIAL_LIDAR_CASES, SENSOR_NAMES, WINDOW_NAMES, WINDOW_R

NEEDED = ("windows", "lidar_only", "lidar_gating", "lidar_gate", "teacher_crop", "mmen_routes", "s3_lr", "s3_bn",
          "mmen")


@dataclass
class _Cells:
    """Formats one metric's cell for diagnosis.md and records its row of diagnosis.csv, in the order asked."""

    idx: RunIndex
    rows: list[list[object]] = field(default_factory=list)

    def __call__(self, network: str, metric: str, part: str, case: object = "-", digits: int = 4) -> str:
        s = stat(self.idx.values(network, metric))
        self.rows.append([part, network, case, metric, s.mean, s.std, s.lo, s.hi, s.n])
        return s.cell(digits)


def diagnosis_table(idx: RunIndex, out: Path, profile_tag: str, fingerprint: str) -> list[Path]:
    """Write ``diagnosis.{csv,md}``: sections (a)-(f) of the module docstring, one csv row per cell shown."""
    missing = [n for n in NEEDED if not idx.seeds(n)]
    cell = _Cells(idx)
    # the sections fill cell.rows as they are built, so diagnosis.csv follows diagnosis.md
    md = ["# Diagnosis (`make diagnose`)\n\n", provenance(idx, profile_tag, fingerprint), banner(missing),
          "\nTest MSE, mean ± std over seeds (95% intervals in diagnosis.csv).\n",
          _fixed_windows(cell), _choosing_the_window(cell), _distillation(cell), _forced_routes(cell),
          _crop_on_disabled(cell), _step3_training(cell)]
    paths = [out / "diagnosis.csv", out / "diagnosis.md"]
    write_all({paths[0]: csv_text(["part", "network", "case", "metric", "mean", "std", "ci95_low", "ci95_high",
                                   "n_seeds"], cell.rows),
               paths[1]: "".join(md)})  # all or none
    return finish("diagnosis", paths, missing)


def _fixed_windows(cell: _Cells) -> str:
    """(a) Each fixed LiDAR window against the full scan and the learned crop, overall and per steering bin."""
    t = [(f"window r = {r:+g} ({name})", cell("windows", f"test_mse_window_{name}", "a"))
         for r, name in zip(WINDOW_R, WINDOW_NAMES, strict=True)]
    t += [("the window with the lowest validation MSE", cell("windows", "test_mse_window_chosen", "a")),
          ("the lowest of the five test MSEs (picked on test: a bound)", cell("windows", "test_mse_window_best", "a")),
          ("learned crop (s13, LiDAR with gating)", cell("lidar_gating", "test_mse_case0", "a")),
          ("full scan (lidar_only)", cell("lidar_only", "test_mse_case0", "a"))]
    return ("\n## (a) Fixed 60-degree LiDAR windows (LiDAR expert + head), clean test inputs\n\n"
            + markdown_table(("LiDAR input", "test MSE"), t, "lr")
            + "\nPer steering bin (test MSE of each window on the frames of that bin):\n\n"
            + markdown_table(("window", *(b.label for b in STEER_BINS)),
                             [(name, *(cell("windows", f"test_mse_window_{name}_bin{k}", "a_bin", 0, 3)
                                       for k in range(len(STEER_BINS)))) for name in WINDOW_NAMES],
                             "l" + "r" * len(STEER_BINS)))


def _choosing_the_window(cell: _Cells) -> str:
    """(b) The turn-side rule and the five windows' mean against the best fixed window."""
    return "\n## (b) Choosing the window\n\n" + markdown_table(("rule", "test MSE"), [
        ("the crop toward the true turn side (rightmost if steer > 0.33, leftmost if < -0.33, else centre; reads "
         "the label)", cell("windows", "test_mse_window_rule", "b")),
        ("the mean of the five windows' predictions", cell("windows", "test_mse_window_mean5", "b")),
        ("best fixed window (chosen on validation)", cell("windows", "test_mse_window_chosen", "b"))], "lr")


def _distillation(cell: _Cells) -> str:
    """(c) s13 cropping where the s11 teacher points, and s12's agreement with the teacher."""
    return "\n## (c) The LiDAR gate's distillation (step 1.2)\n\n" + markdown_table(("", "value"), [
        ("s13 cropping at the s11 teacher's g_L: test MSE", cell("teacher_crop", "test_mse_teacher_crop", "c")),
        ("s13 cropping at its own G^L (the student): test MSE", cell("teacher_crop", "test_mse_student_crop", "c")),
        ("mean absolute difference of g_L, student vs teacher",
         cell("teacher_crop", "test_gl_abs_diff", "c", digits=3)),
        ("overlap of the student's crop with the teacher's (1 = same columns)",
         cell("teacher_crop", "test_crop_overlap", "c", digits=3)),
        ("s12: the student's most likely window = the teacher's (% of test frames)",
         cell("lidar_gate", "test_window_acc", "c", digits=1))], "lr")


def _forced_routes(cell: _Cells) -> str:
    """(d) The trained MMEN with its route forced to each sensor, per case, with the gate's regret."""
    t = [(f"({c})", cell("mmen_routes", f"test_mse_case{c}", "d", c),
          *(cell("mmen_routes", f"test_mse_case{c}_route_{s}", "d", c) for s in SENSOR_NAMES),
          cell("mmen_routes", f"test_regret_case{c}", "d", c),
          cell("mmen_routes", f"test_mse_case{c}_oracle", "d", c)) for c in FAILURE_CASES]
    return ("\n## (d) MMEN with the route forced to each sensor\n\n"
            "Regret: the gate's test MSE minus the best fixed route's (>= 0 means a fixed sensor would have done at "
            "least as well); per-frame oracle: the best of the four routes on each frame (reads the label).\n\n"
            + markdown_table(("case", "gate", *(f"forced {s}" for s in SENSOR_NAMES), "regret", "per-frame oracle"),
                             t, "lrrrrrrr"))


def _crop_on_disabled(cell: _Cells) -> str:
    """(e) In cases 3-5, how much of the LiDAR crop falls on the disabled columns, and what it costs."""
    t = [(f"({c})", cell("mmen_routes", f"test_lidar_routed_case{c}", "e", c, 3),
          cell("mmen_routes", f"test_crop_disabled_share_case{c}", "e", c, 3),
          cell("mmen_routes", f"test_crop_hits_disabled_case{c}", "e", c, 3),
          cell("mmen_routes", f"test_mse_case{c}_crop_hits_disabled", "e", c),
          cell("mmen_routes", f"test_mse_case{c}_route_lidar", "e", c)) for c in PARTIAL_LIDAR_CASES]
    return ("\n## (e) The LiDAR crop on disabled columns (cases 3-5)\n\n"
            + markdown_table(("case", "routed to LiDAR", "disabled share of its crop", "frames: LiDAR and crop on "
                              "disabled columns", "LiDAR MSE on those frames", "LiDAR MSE, all frames"), t, "lrrrrr"))


def _step3_training(cell: _Cells) -> str:
    """(f) Step 3 at 1e-3, and with the camera experts' BatchNorm statistics kept, against the paper's step 3, per
    case, next to the LiDAR route's starting point (s13)."""
    variants = ("mmen", "s3_lr", "s3_bn")
    t = [(f"({c})", *(cell(n, f"test_mse_case{c}", "f", c) for n in variants)) for c in FAILURE_CASES]
    t += [("Avg.", *(cell(n, "test_mse_avg", "f", "avg") for n in variants))]
    return ("\n## (f) Step 3's training\n\n"
            "Step 3 starts its LiDAR route from s13's expert but with a new head, which must learn anew to read "
            "the expert's features and g_L (the crop's position). Is what MMEN loses against s13 the rate that "
            "head learns at? MMEN as the paper trains it (1e-4) against the same stage at the rate of steps 1 "
            "and 2 (1e-3, `s3_lr`). Step 3 also trains each expert on the sub-batch the main gate routes to it "
            "(a handful of samples for a camera), and BatchNorm re-estimates its statistics from those: `s3_bn` "
            "keeps the camera experts' BatchNorm statistics from s21_case2 (eval mode; every weight still "
            f"trains). s13 alone, clean: {cell('lidar_gating', 'test_mse_case0', 'f', 0)}.\n\n"
            + markdown_table(("case", "MMEN, step 3 at 1e-4 (the paper)", "step 3 at 1e-3",
                              "step 3, camera experts' BatchNorm kept"), t, "lrrr"))
