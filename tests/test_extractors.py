"""Every extractor reproduces its appendix table: each layer's output size, and the final vector."""

import pytest
import torch
from torch import nn

from mmx_bench.nets.extractors import SPECS, Extractor


@pytest.mark.parametrize("name", list(SPECS))
def test_every_layer_matches_the_appendix_table(name: str) -> None:
    spec = SPECS[name]
    ex = Extractor(spec).eval()
    sizes: list[tuple[int, ...]] = []
    # The table's "output size" is after conv + BN + ReLU, before the pool.
    relus = [m for m in ex.body if isinstance(m, nn.ReLU)]
    hooks = [r.register_forward_hook(lambda m, i, o: sizes.append(tuple(o.shape[1:]))) for r in relus]
    with torch.no_grad():
        out = ex(torch.rand(2, *spec.in_shape))
    for h in hooks:
        h.remove()
    assert sizes == [c.size for c in spec.convs]
    assert out.shape == (2, spec.out_dim)


def test_output_sizes_are_512_128_512_128_512() -> None:
    assert [s.out_dim for s in SPECS.values()] == [512, 128, 512, 128, 512]


def test_lidar_full_ends_in_768_by_512_linear() -> None:
    ex = Extractor(SPECS["LiDAR_full expert"])
    assert ex.linear is not None and tuple(ex.linear.weight.shape) == (512, 768)


def test_camera_expert_pool_after_conv3_has_padding_1() -> None:
    pools = [m for m in Extractor(SPECS["Camera Expert"]).body if isinstance(m, nn.MaxPool2d)]
    assert pools[2].kernel_size == (3, 3) and pools[2].padding == (1, 1)
