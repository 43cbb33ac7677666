"""Building a network from its weights without the random initialisation: the same network, refused
weights that do not cover it; what a loaded network runs with (its own copy of the weights, channels-last
on the CPU)."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from learn.checkpoint import Checkpoint, ModelSpec
from learn.deploy.export import example_inputs
from learn.deploy.inference import DepthPredictor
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


# Loads a checkpoint, overwrites its file in place (as `cp` over it does: truncated first), then runs the
# network: weights mapped from the file instead of read would end the process in SIGBUS here.
OVERWRITTEN = """
import sys, torch
from learn.checkpoint import Checkpoint, ModelSpec, save_checkpoint
from learn.deploy.inference import DepthPredictor
spec = ModelSpec(arch="monodepth2l", num_layers=18, min_depth=0.1, max_depth=100.0, height=64, width=192, beams=4,
                 prior="ground", prior_bound=0.3)
save_checkpoint(sys.argv[1], Checkpoint(spec, {}, spec.build().state_dict()))
predictor = DepthPredictor.load(sys.argv[1])
open(sys.argv[1], "wb").close()
predictor.warm_up()
print("ran")
"""


def test_a_loaded_network_runs_after_its_checkpoint_file_is_overwritten(tmp_path) -> None:
    r = subprocess.run([sys.executable, "-c", OVERWRITTEN, str(tmp_path / "model.pt")], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ran", (r.returncode, r.stderr[-2000:])


@pytest.mark.parametrize("trained_as", [torch.contiguous_format, torch.channels_last],
                         ids=["contiguous", "channels_last"])
def test_a_loaded_network_runs_channels_last_on_the_cpu_whatever_its_checkpoint(trained_as) -> None:
    spec = SPECS[0]
    torch.manual_seed(3)
    source = spec.build().eval()
    weights = source.to(memory_format=trained_as).state_dict()
    predictor = DepthPredictor.from_checkpoint(Checkpoint(spec, {}, weights), "cpu", precision="fp32")
    convs = [p for p in predictor.network.parameters() if p.dim() == 4]
    assert all(p.is_contiguous(memory_format=torch.channels_last) for p in convs)
    assert sum(not p.is_contiguous() for p in convs) > len(convs) // 2   # (1x1 kernels are both at once)
    inputs = example_inputs(spec, batch=1)
    with torch.no_grad():
        expected = source.to(memory_format=torch.contiguous_format)(*inputs)[0]
        torch.testing.assert_close(predictor.network(*inputs)[0], expected, rtol=1e-4, atol=1e-6)


def test_a_training_network_validated_through_a_predictor_keeps_its_layout() -> None:
    spec = SPECS[0]
    model = spec.build().to(memory_format=torch.contiguous_format)
    predictor = DepthPredictor(model, spec, "cpu")
    with torch.no_grad():
        predictor.network(*example_inputs(spec, batch=1))
    assert predictor.network is model
    assert all(p.is_contiguous() for p in model.parameters())
