"""LPIPS availability: a callable, or a reason that says what to install or where to put the weights."""
from __future__ import annotations

import importlib.util

from drivepose_metrics import lpips_backend


def test_missing_lpips_says_what_to_install(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(lpips_backend, "_find_spec", lambda name: None if name == "lpips" else real(name))
    reason = lpips_backend.load_lpips()
    assert reason == "lpips not installed: pip install lpips torchvision"


def test_missing_backbone_weights_name_the_file_and_the_folder(monkeypatch, tmp_path):
    monkeypatch.setattr(lpips_backend, "_find_spec", lambda name: object())  # pretend torch, lpips, torchvision
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    reason = lpips_backend.load_lpips("alex")
    expected = tmp_path / "hub" / "checkpoints" / "alexnet-owt-7be5be79.pth"
    assert isinstance(reason, str) and reason.startswith(f"backbone weights missing at {expected}")
    assert "put alexnet-owt-7be5be79.pth in $TORCH_HOME/hub/checkpoints" in reason


def test_this_environment_gives_a_callable_or_a_reason():
    result = lpips_backend.load_lpips()
    assert callable(result) or (isinstance(result, str) and result)
    assert lpips_backend.unavailable_reason("resnet").startswith("unknown LPIPS backbone")
