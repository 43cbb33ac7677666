"""Building a network from its weights without the random initialisation: the same network, refused
weights that do not cover it."""

from __future__ import annotations

import pytest
import torch

from learn.checkpoint import ModelSpec
from learn.deploy.export import example_inputs
from learn.networks.no_init import build_with_weights

SPECS = [ModelSpec(arch="monodepth2l", num_layers=18, min_depth=0.1, max_depth=100.0, height=64, width=192, beams=4,
                   prior="ground", prior_bound=0.3),
         ModelSpec(arch="nlspn", num_layers=18, min_depth=0.1, max_depth=100.0, height=64, width=192, beams=4)]


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.arch)
def test_a_network_built_from_its_weights_is_the_network_they_came_from(spec) -> None:
    torch.manual_seed(3)
    source = spec.build().eval()
    torch.manual_seed(5)
    built = build_with_weights(spec.build, source.state_dict()).eval()
    after = torch.rand(3)
    torch.manual_seed(5)
    assert torch.equal(after, torch.rand(3))    # no random fill drew from the generator while it was built
    for (name, a), (name_b, b) in zip(source.state_dict().items(), built.state_dict().items(), strict=True):
        assert name == name_b and torch.equal(a, b), name
    inputs = example_inputs(spec, batch=1)
    with torch.no_grad():
        torch.testing.assert_close(built(*inputs)[0], source(*inputs)[0], rtol=0, atol=0)
    # Random fills work again once it is built.
    assert torch.empty(1000).uniform_().std() > 0.2


def test_weights_that_leave_a_tensor_out_are_refused() -> None:
    spec = SPECS[0]
    weights = spec.build().state_dict()
    weights.pop(next(iter(weights)))
    with pytest.raises(RuntimeError, match="Missing key"):
        build_with_weights(spec.build, weights)
