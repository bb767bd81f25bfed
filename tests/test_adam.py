"""agents.adam.FusedAdam: the steps and saved state of torch.optim.Adam(fused=True), without importing torch._dynamo."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from agents.adam import FusedAdam


def _model(seed: int) -> torch.nn.Module:
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(7, 5), torch.nn.ReLU(), torch.nn.Linear(5, 1))


def _steps(model: torch.nn.Module, opt, k: int, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    for _ in range(k):
        x = torch.randn(16, 7, generator=g)
        opt.zero_grad()
        (model(x) ** 2).mean().backward()
        opt.step()


def test_steps_are_torch_adams_bit_for_bit() -> None:
    ours, theirs = _model(0), _model(0)
    a = FusedAdam(ours.parameters(), lr=3e-3)
    b = torch.optim.Adam(theirs.parameters(), lr=3e-3, fused=True)
    _steps(ours, a, 25, 1)
    _steps(theirs, b, 25, 1)
    for p, q in zip(ours.parameters(), theirs.parameters(), strict=True):
        assert torch.equal(p, q)


@pytest.mark.parametrize("direction", ["torch_to_ours", "ours_to_torch"])
def test_state_dicts_cross_load_and_resume_identically(direction: str) -> None:
    """A checkpoint of either optimizer resumes with the other exactly as with itself."""
    first, reference = _model(2), _model(2)
    make_first = (lambda m: torch.optim.Adam(m.parameters(), lr=1e-3, fused=True)) if direction == "torch_to_ours" \
        else (lambda m: FusedAdam(m.parameters(), lr=1e-3))
    make_second = (lambda m: FusedAdam(m.parameters(), lr=1e-3)) if direction == "torch_to_ours" \
        else (lambda m: torch.optim.Adam(m.parameters(), lr=1e-3, fused=True))
    opt = make_first(first)
    _steps(first, opt, 10, 3)
    resumed = make_second(first)
    resumed.load_state_dict(opt.state_dict())
    _steps(first, resumed, 10, 4)
    ref = torch.optim.Adam(reference.parameters(), lr=1e-3, fused=True)
    _steps(reference, ref, 10, 3)
    _steps(reference, ref, 10, 4)
    for p, q in zip(first.parameters(), reference.parameters(), strict=True):
        assert torch.equal(p, q)


def test_a_state_that_does_not_fit_is_refused() -> None:
    small, big = _model(0), torch.nn.Linear(3, 2)
    opt = FusedAdam(small.parameters(), lr=1e-3)
    _steps(small, opt, 1, 0)
    with pytest.raises(ValueError, match="parameters"):
        FusedAdam(big.parameters(), lr=1e-3).load_state_dict(opt.state_dict())
    other = _model(1)
    mismatched = FusedAdam([other[2].weight, other[0].weight, other[0].bias, other[2].bias], lr=1e-3)
    with pytest.raises(ValueError, match="shape"):
        mismatched.load_state_dict(opt.state_dict())


def test_training_setup_does_not_import_dynamo() -> None:
    """The reason this optimizer exists: a trainer's networks and optimizers leave torch._dynamo unimported."""
    code = ("import sys, numpy as np; from agents.maddpg import Config, Trainer; t = Trainer(Config(), 2, 10, 12); "
            "z = lambda *s: np.zeros((60, *s), np.float32); "
            "t.buffer.add_block(z(2, 10), z(12), z(2), z(2), z(2, 10), z(12), z()); t.update(); "
            "print('torch._dynamo' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
