"""Table III's FLOPs column, counted with fvcore at batch 1 on the paper's input sizes.

fvcore counts one flop per multiply-accumulate and adds BatchNorm. The paper's convention
is 2 x the multiply-accumulates of the conv and linear layers (the camera expert alone is
25.3M MACs = 50.6M FLOPs), which we take from fvcore's per-operator counts. Both are
reported. Counting always runs on the eager model (fvcore traces with TorchScript).
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from mmx_bench import tracking
from mmx_bench.config import results_root
from mmx_bench.io import as_is, atomic_write_text, csv_text, markdown_table
from mmx_bench.nets import FlopRow, NetworkSpec, SteeringNet, flop_rows
from mmx_bench.sensors import CAMS_SHAPE, LIDAR_SHAPE

MAC_OPS = ("conv", "linear", "addmm", "matmul", "bmm", "einsum")  # fvcore's names for MAC-counted ops
COLUMNS = ("network", "paper_mflops", "fvcore_mflops", "mflops", "rel_err")


class RoutedMMEN(nn.Module):
    """MMEN with the main gate's choice forced to one sensor (top-k: to k sensors), to count one route.

    It returns the main gate's logits too: a TorchScript trace drops any computation whose
    result is unused, and the main gate runs on every sample in the real network.
    """

    def __init__(self, net: SteeringNet, row: FlopRow) -> None:
        super().__init__()
        self.net, self.row = net, row

    def forward(self, cams: torch.Tensor, lidar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        route = self.row.route_tensor(cams.shape[0]).to(cams.device)
        out = self.net.forward_aux(cams, lidar, route=route)
        return out["steer"], out["gate_logits"]


def _paper_cell(mflops: float | None) -> str:
    return "-" if mflops is None else f"{mflops:.2f}"


def example_inputs(batch: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.zeros(batch, *CAMS_SHAPE, dtype=torch.uint8), torch.zeros(batch, *LIDAR_SHAPE)


def row_module(row: FlopRow, spec: NetworkSpec) -> nn.Module:
    net = spec.cls().eval()
    return RoutedMMEN(net, row) if row.route is not None else net


@dataclass(frozen=True)
class FlopCount:
    fvcore: float  # fvcore's total (1 per MAC, plus BatchNorm)
    paper: float  # 2 x MACs of conv and linear layers
    by_operator: dict[str, int]
    params: int


def count_flops(module: nn.Module, inputs: tuple[torch.Tensor, ...] | None = None) -> FlopCount:
    from fvcore.nn import FlopCountAnalysis

    inputs = inputs if inputs is not None else example_inputs()
    logging.getLogger("fvcore").setLevel(logging.ERROR)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TorchScript's tracer warnings about data-dependent routing
        fa = FlopCountAnalysis(module.eval(), inputs)
        fa.unsupported_ops_warnings(False).uncalled_modules_warnings(False)
        ops = dict(fa.by_operator())
        total = fa.total()
    paper = 2 * sum(v for k, v in ops.items() if k in MAC_OPS)
    params = sum(p.numel() for p in module.parameters())
    return FlopCount(float(total), float(paper), ops, params)


@dataclass(frozen=True)
class CountedRow:
    """One Table III row counted: the cells of ``flops.csv`` / ``flops.md`` and what they came from."""

    network: str  # the row's id
    paper_row: str  # the row's name in the paper's table
    paper_mflops: float | None  # None: a row beyond the paper
    fvcore_mflops: float  # fvcore's total, in MFLOPs
    mflops: float  # the paper's convention, in MFLOPs
    rel_err: float | None  # mflops / paper_mflops - 1; None where paper_mflops is
    count: FlopCount
    row: FlopRow
    spec: NetworkSpec

    def as_row(self) -> dict[str, object]:
        """The row as ``flops.csv`` holds it, by :data:`COLUMNS`."""
        return {"network": self.network, "paper_mflops": self.paper_mflops, "fvcore_mflops": self.fvcore_mflops,
                "mflops": self.mflops, "rel_err": self.rel_err}


def counted_rows() -> list[CountedRow]:
    out = []
    for row, spec in flop_rows():
        fc = count_flops(row_module(row, spec))
        mflops = fc.paper / 1e6
        out.append(CountedRow(
            network=row.id,
            paper_row=row.paper_row,
            paper_mflops=row.paper_mflops,
            fvcore_mflops=round(fc.fvcore / 1e6, 4),
            mflops=round(mflops, 4),
            rel_err=None if row.paper_mflops is None else round(mflops / row.paper_mflops - 1, 6),
            count=fc,
            row=row,
            spec=spec,
        ))
    return out


def write_flops(rows: list[CountedRow], out_dir: Path) -> tuple[Path, Path]:
    csv_path, md_path = out_dir / "flops.csv", out_dir / "flops.md"
    cells = [r.as_row() for r in rows]
    atomic_write_text(csv_path, csv_text(COLUMNS, ([c[k] for k in COLUMNS] for c in cells), as_is))
    body = [
        (r.network, r.paper_row, _paper_cell(r.paper_mflops), f"{r.fvcore_mflops:.2f}", f"{r.mflops:.2f}",
         "-" if r.rel_err is None else f"{100 * r.rel_err:+.2f}%")
        for r in rows
    ]
    md = (
        "# Table III, FLOPs column (batch 1, the paper's input sizes)\n\n"
        "`mflops` follows the paper's convention (2 x multiply-accumulates of conv and linear layers);\n"
        "`fvcore_mflops` is fvcore's total (1 per multiply-accumulate, plus BatchNorm).\n"
        "Rows marked \"beyond the paper\" have no paper number (`-`).\n"
        "Generated by `make flops` from the networks in `mmx_bench/nets/`.\n\n"
        + markdown_table(("network", "paper row", "paper MFLOPs", "fvcore MFLOPs", "MFLOPs", "rel. err."), body,
                         "llrrrr")
    )
    atomic_write_text(md_path, md)
    return csv_path, md_path


def log_flops(rows: list[CountedRow], uri: str | None = None) -> list[str]:
    ids = []
    for r in rows:
        fc, row = r.count, r.row
        tags = tracking.run_tags("flops", r.spec.stage, row.id)
        paper: dict[str, float] = {}  # a row beyond the paper has neither
        if r.paper_mflops is not None and r.rel_err is not None:
            paper = {"paper_mflops": r.paper_mflops, "rel_err": r.rel_err}
        ids.append(tracking.log_finished_run(
            tracking.FLOPS_EXPERIMENT, f"flops-{row.id}", tags,
            params={"batch": 1, "route": row.route if row.route is not None else "-", "paper_row": row.paper_row},
            metrics={"flops_fvcore": fc.fvcore, "flops_paper": fc.paper, "params": fc.params} | paper,
            uri=uri,
        ))
    return ids


def main(out_dir: Path | None = None, log: bool = True) -> list[CountedRow]:
    out_dir = out_dir or results_root()
    if log:
        tracking.check_tracking_uri()
    rows = counted_rows()
    csv_path, md_path = write_flops(rows, out_dir)
    print(md_path.read_text())
    if log:
        log_flops(rows)
        print(f"logged {len(rows)} runs to experiment {tracking.FLOPS_EXPERIMENT} at {tracking.tracking_uri()}")
    print(f"wrote {csv_path} and {md_path}")
    return rows
