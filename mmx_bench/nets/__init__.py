"""Plain ``nn.Module`` networks and their registry.

Importing this package registers every network family and the two gates that train on their own;
iterate with :func:`list_networks` / :func:`flop_rows` instead of listing networks by hand.
"""

# isort: off
# Registration order is Table III's row order.
from mmx_bench.nets import references  # noqa: F401
from mmx_bench.nets import fusion  # noqa: F401
from mmx_bench.nets import experts  # noqa: F401
from mmx_bench.nets import topk  # noqa: F401  (beyond the paper: after MMEN's rows)
from mmx_bench.nets import gates  # noqa: F401  (G^L and G^M, trained by stages s12 and s22)
# isort: on
from mmx_bench.nets.base import (
    FlopRow,
    NetworkSpec,
    SteeringNet,
    check_inputs,
    create_network,
    flop_rows,
    list_networks,
    network_spec,
    register_network,
)

__all__ = [
    "FlopRow",
    "NetworkSpec",
    "SteeringNet",
    "check_inputs",
    "create_network",
    "flop_rows",
    "list_networks",
    "network_spec",
    "register_network",
]
