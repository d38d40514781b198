"""Closed-loop driving (docs/design.md section 8b): trained networks steer the simulated truck.

``schedules``: the failure schedules, the same for every network; ``episodes``: all episodes of one
network stepped together, sensors rendered at the truck's actual pose; ``metrics``: interventions,
autonomy and the rest, per episode and per case.
"""
