"""Shared helpers: the device check that every torch component goes through, and the argument checks."""

import numpy as np
import pytest
import torch

from sb3_sequel import PreferenceCallback, PreferenceDataset, RewardModel
from sb3_sequel.utils import check_int, check_sizes, resolve_device
from sb3_sequel.vae import SegmentVAE


@pytest.fixture(params=["cpu build", "cuda build without a driver"])
def torch_build(request, monkeypatch):
    """This torch (CPU build here) and a CUDA build on a machine without an NVIDIA driver, as pip brings on Linux."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 0)
    monkeypatch.setattr(torch.version, "cuda", None if request.param == "cpu build" else "12.8")
    return request.param


def test_cpu_and_auto_resolve_to_the_cpu(torch_build):
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cpu")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")


@pytest.mark.parametrize("device", ["cuda", "cuda:0", 0, "cuda:3", torch.device("cuda", 1)])
def test_an_unusable_gpu_is_a_value_error_that_says_what_to_do(torch_build, device):
    with pytest.raises(ValueError) as info:
        resolve_device(device)
    message = str(info.value)
    assert message.startswith(f"device {device!r} is not usable: ") and message.endswith("available: cpu")
    why = "this torch is a CPU build" if torch_build == "cpu build" else "no NVIDIA driver or GPU is usable"
    assert why in message


def test_a_gpu_index_beyond_the_machine_is_refused(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    with pytest.raises(ValueError, match=r"device 'cuda:2' is not usable: this machine has 2 CUDA GPU\(s\); "
                                         r"available: cpu, cuda, cuda:0, cuda:1"):  # fmt: skip
        resolve_device("cuda:2")


@pytest.mark.parametrize("device", ["gpu", "cuda:x", "", 1.5, None, [0]])
def test_a_bad_device_string_names_the_argument(device):
    with pytest.raises(ValueError, match=r"^device must be a torch device such as 'cpu', 'cuda', 'cuda:1' or 'auto', got "):
        resolve_device(device)


@pytest.mark.parametrize(
    "factory",
    [
        lambda d: RewardModel(3, 2, device=d),
        lambda d: SegmentVAE(feature_dim=4, segment_length=8, device=d),
        lambda d: PreferenceCallback(device=d),
    ],
    ids=["RewardModel", "SegmentVAE", "PreferenceCallback"],
)
def test_every_component_refuses_an_unusable_device_up_front(torch_build, factory):
    with pytest.raises(ValueError, match=r"^device 0 is not usable"):
        factory(0)


def test_one_integer_check_and_one_width_check_serve_every_module():
    assert check_int("n", np.int64(3), 1) == 3 and check_int("n", 4.0, 1, 5) == 4
    with pytest.raises(ValueError, match=r"^n must be in \[1, 5\], got 6"):
        check_int("n", 6, 1, 5)
    assert check_sizes("hidden_sizes", [64.0, "32"]) == (64, 32)
    for bad in ([], [0], "x", None):
        with pytest.raises(ValueError, match=r"^hidden_sizes must be a non-empty list of positive widths"):
            check_sizes("hidden_sizes", bad)
    with pytest.raises(ValueError, match=r"^latent_dim must be an integer, got 1.5"):
        SegmentVAE(3, 8, latent_dim=1.5)
    with pytest.raises(ValueError, match=r"^length must be in \[1, inf\), got 0"):
        PreferenceDataset(0, 3, 1)
    with pytest.raises(ValueError, match=r"^hidden_sizes must be a non-empty list of positive widths, got \[0\]"):
        RewardModel(3, 1, hidden_sizes=[0])
