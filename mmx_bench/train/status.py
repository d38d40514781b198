"""``make status``: what a long make target (``make results`` by default) has finished, what it has left, and
about how long the rest takes.

The plan is make's own: ``make -n TARGET`` prints every command make would run, and this module reads the
stage, drive and robustness commands out of it, so the status cannot disagree with the Makefile. A stage is
finished when its file ``runs/<tag>/seed<S>/<stage>.pt`` exists; one whose work folder exists without it is
in flight: *running* while a trainer holds the folder's lock, else *stopped* (make resumes it from its last
epoch). The time left spreads the finished stages' recorded wall times, per unit of ``matrix.stage_cost``,
over the stages left: stage time, which ``make -jN`` divides by about N.
"""

from __future__ import annotations

import fcntl
import re
from collections.abc import Iterable
from dataclasses import dataclass, field

from mmx_bench.config import STAGE_DIRS, list_stages
from mmx_bench.io import fmt_s
from mmx_bench.train.checkpoints import stage_paths
from mmx_bench.train.matrix import finished_seconds, stage_cost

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
    lock = work / ".lock"
    if lock.is_file():
        with open(lock) as f:
            try:
                fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)  # free: nobody trains it now
            except BlockingIOError:
                return f"running (PID {f.read().strip() or '?'})"
    return "stopped"


def status(plan: Plan, tag: str, seeds: list[int], jobs: int = 2) -> str:
    """The status text of profile tag ``tag``: per folder of stages, how many of ``seeds`` are finished and
    left with their time; what is in flight; then the evaluations and reports still to run."""
    paths_for_seed = {seed: stage_paths(tag, seed) for seed in seeds}
    groups = {g: list_stages(g) for g in STAGE_DIRS}
    group_of = {s: g for g, stages in groups.items() for s in stages}
    costs = {s: stage_cost(s) for s in group_of}
    cost = lambda s: costs.get(s, 1.0)  # noqa: E731 (a stage this checkout does not know: 1 unit)
    done_s = done_cost = 0.0
    rows = []  # (folder, finished count, the (stage, seed) left)
    for g in STAGE_DIRS:
        finished = [(s, p.final(s)) for p in paths_for_seed.values() for s in groups[g] if p.final(s).is_file()]
        done_s += sum(finished_seconds(f) for _, f in finished)
        done_cost += sum(cost(s) for s, _ in finished)
        rows.append((g, len(finished), [(s, seed) for s, seed in plan.stages if group_of.get(s) == g]))
    rate = done_s / done_cost if done_cost > 0 else None  # seconds per cost unit

    def time(left: list[tuple[str, int]], parallel: int = 1) -> str:
        return fmt_s(rate * sum(cost(s) for s, _ in left) / parallel) if rate is not None else "?"

    head = (f"[status] {tag}, seeds {' '.join(map(str, seeds))}: {sum(r[1] for r in rows)} stages finished, "
            f"{len(plan.stages)} left, ")
    head += (f"about {time(plan.stages)} of stage time (about {time(plan.stages, jobs)} with make -j{jobs})"
             if rate is not None else "their time is estimated once a stage has finished")
    lines = [head, "",
             "| stages | finished | left | stage time left |", "| --- | ---: | ---: | ---: |"]
    other = [(s, seed) for s, seed in plan.stages if s not in group_of]
    rows += [("other", 0, other)] if other else []
    lines += [f"| {g} | {n} | {len(left)} | {time(left)} |" for g, n, left in rows]
    flight = [f"{s} seed {seed}: {st}" for s, seed in plan.stages
              if (st := stage_state(tag, seed, s)) == "stopped" or st.startswith("running")]
    lines += ["", "In flight: " + ("; ".join(flight) if flight else "none")]
    then = [f"{k} {len(v)} left ({_done(k, tag, seeds)} done)" for k, v in sorted(plan.evaluations.items())]
    then += [", ".join(plan.commands)] if plan.commands else []
    lines.append("Then: " + ("; ".join(then) if then else "nothing"))
    return "\n".join(lines) + "\n"


def _done(command: str, tag: str, seeds: list[int]) -> int:
    """How many (network, seed) of ``seeds`` the evaluation ``command`` (drive-net, robustness-net) has finished."""
    from mmx_bench.drive.run import drive_networks

    kind = command.removesuffix("-net")
    return sum(stage_paths(tag, s).evaluation(kind, n).is_file() for s in seeds for n in drive_networks())
