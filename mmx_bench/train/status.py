"""``make status``: what a long make target (``make results`` by default) has finished, what it has left, and
about how long the rest takes.

The plan is make's own: ``make -n TARGET`` prints every command make would run, and this module reads the
stage, drive and robustness commands out of it, so the status cannot disagree with the Makefile. A stage is
finished when its file ``runs/<tag>/seed<S>/<stage>.pt`` exists and make does not plan it again; one whose
work folder exists without it is in flight: *running* while the trainer whose PID its lock file holds is
alive, else *stopped* (make resumes it from its last epoch). The time left spreads the finished stages'
recorded wall times, per unit of ``matrix.stage_cost``, over the stages left: stage time, which ``make -jN``
divides by about N.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from mmx_bench.config import STAGE_DIRS, list_stages
from mmx_bench.io import fmt_s
from mmx_bench.train.checkpoints import stage_paths
from mmx_bench.train.matrix import seconds_per_cost, stage_cost

_STAGE = re.compile(r"-m mmx_bench (train|drive-net|robustness-net) (\S+) .*?--seed (\d+)")
_OTHER = re.compile(r"-m mmx_bench ([a-z][a-z0-9-]*)")


@dataclass
class Plan:
    """What ``make -n`` would run, each once (a dry run of ``make results`` lists a stage in every step
    that needs it)."""

    stages: list[tuple[str, int]] = field(default_factory=list)  # (stage, seed), in make's order
    evaluations: dict[str, set[tuple[str, int]]] = field(default_factory=dict)  # drive-net / robustness-net
    commands: list[str] = field(default_factory=list)  # the report and table commands


def read_plan(lines: Iterable[str]) -> Plan:
    plan = Plan()
    for line in lines:
        if m := _STAGE.search(line):
            kind, name, seed = m.group(1), m.group(2), int(m.group(3))
            if kind == "train":
                if (name, seed) not in plan.stages:
                    plan.stages.append((name, seed))
            else:
                plan.evaluations.setdefault(kind, set()).add((name, seed))
        elif (m := _OTHER.search(line)) and m.group(1) not in plan.commands:
            plan.commands.append(m.group(1))
    return plan


def stage_state(tag: str, seed: int, stage: str) -> str:
    """``finished``, ``running (PID n)``, ``stopped`` (resumable) or ``not started``."""
    paths = stage_paths(tag, seed)
    if paths.final(stage).is_file():
        return "finished"
    work = paths.workdir(stage)
    if not work.is_dir():
        return "not started"
    pid = _trainer(work / ".lock")
    return f"running (PID {pid})" if pid else "stopped"


def _trainer(lock: Path) -> int | None:
    """The live process whose PID the stage's lock file holds, if any. Read, never locked: taking even a
    shared lock for a moment could make a trainer that starts just then refuse (its lock is non-blocking)."""
    try:
        pid = int(lock.read_text().strip())
        os.kill(pid, 0)
    except (OSError, ValueError):
        return None  # no lock file, an empty one, or its trainer has exited
    cmdline = Path(f"/proc/{pid}/cmdline")
    if cmdline.is_file() and b"mmx_bench" not in cmdline.read_bytes():
        return None  # the PID went to another program since
    return pid


def status(plan: Plan, tag: str, seeds: list[int], jobs: int = 2) -> str:
    """The status text of profile tag ``tag``: per folder of stages, how many of ``seeds`` are finished and
    left with their time; what is in flight; then the evaluations and reports still to run."""
    if jobs < 1:
        raise ValueError(f"jobs {jobs}: expected 1 or more (the make -j the time is divided by)")
    seeds = sorted(set(seeds) | {seed for _, seed in plan.stages})  # CHECK_SEEDS may reach beyond SEEDS
    groups = {g: list_stages(g) for g in STAGE_DIRS}
    costs = {s: stage_cost(s) for stages in groups.values() for s in stages}

    def cost(stage: str) -> float:
        return costs.get(stage, 1.0)  # a stage this checkout does not know: one unit

    planned = set(plan.stages)  # a file make will redo (a newer prerequisite) counts as left, not finished
    finished = {g: [(s, seed) for seed in seeds for s in stages
                    if (s, seed) not in planned and stage_paths(tag, seed).final(s).is_file()]
                for g, stages in groups.items()}
    left = {g: [x for x in plan.stages if x[0] in stages] for g, stages in groups.items()}
    if other := [x for x in plan.stages if x[0] not in costs]:
        finished["other"], left["other"] = [], other
    done = [x for f in finished.values() for x in f]
    rate = seconds_per_cost([(s, stage_paths(tag, seed).final(s)) for s, seed in done])

    def time(stages: list[tuple[str, int]], parallel: int = 1) -> str:
        return fmt_s(rate * sum(cost(s) for s, _ in stages) / parallel) if rate is not None else "?"

    head = (f"[status] {tag}, seeds {' '.join(map(str, seeds))}: {len(done)} stages finished, "
            f"{len(plan.stages)} left, ")
    head += (f"about {time(plan.stages)} of stage time (about {time(plan.stages, jobs)} with make -j{jobs})"
             if rate is not None else "their time is estimated once a stage has finished")
    lines = [head, "", "| stages | finished | left | stage time left |", "| --- | ---: | ---: | ---: |"]
    lines += [f"| {g} | {len(finished[g])} | {len(left[g])} | {time(left[g])} |" for g in finished]
    flight = [f"{s} seed {seed}: {st}" for s, seed in plan.stages
              if (st := stage_state(tag, seed, s)) == "stopped" or st.startswith("running")]
    lines += ["", "In flight: " + ("; ".join(flight) if flight else "none")]
    then = [f"{k} {len(v)} left ({_done(k, tag, seeds, v)} done)" for k, v in sorted(plan.evaluations.items())]
    then += [", ".join(plan.commands)] if plan.commands else []
    lines.append("Then: " + ("; ".join(then) if then else "nothing"))
    return "\n".join(lines) + "\n"


def _done(command: str, tag: str, seeds: list[int], planned: set[tuple[str, int]]) -> int:
    """How many (network, seed) of ``seeds`` the evaluation ``command`` (drive-net, robustness-net) has finished
    and make does not plan again."""
    from mmx_bench.drive.run import drive_networks
    from mmx_bench.robust.run import robustness_networks

    kind = command.removesuffix("-net")
    networks = drive_networks() if kind == "drive" else robustness_networks()
    return sum(stage_paths(tag, s).evaluation(kind, n).is_file() and (n, s) not in planned
               for s in seeds for n in networks)
