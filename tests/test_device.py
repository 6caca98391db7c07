"""Devices and precision: auto chooses bf16 only where the hardware computes it."""

import os
import warnings

import pytest
import torch

from viewimag import device as dev
from viewimag.errors import UserError


@pytest.mark.parametrize("flags, expect", [({"avx512f"}, "fp32"), ({"avx512f", "amx_bf16"}, "bf16"),
                                           ({"avx512_bf16"}, "bf16"), (set(), "fp32")])
def test_auto_precision_follows_the_cpu_flags(monkeypatch, flags, expect):
    monkeypatch.setattr(dev, "_cpu_flags", lambda: frozenset(flags))
    cpu = torch.device("cpu")
    assert dev.resolve_precision("auto", cpu) == expect
    assert dev.resolve_precision("fp32", cpu) == "fp32"
    with dev.autocast(cpu, "auto"):
        assert torch.is_autocast_enabled("cpu") == (expect == "bf16")
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == (torch.bfloat16 if expect == "bf16" else torch.float32)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert dev.resolve_precision("bf16", cpu, "agent.precision") == "bf16"
    assert [str(w.message).startswith("agent.precision=bf16: cpu has no bf16 units") for w in caught] == \
        ([True] if expect == "fp32" else [])


def test_cpu_flags_are_read_from_this_machine():
    text = open("/proc/cpuinfo").read()
    assert dev._cpu_flags() and dev._cpu_flags() <= set(text.split())
    with pytest.raises(UserError, match="precision=fp16: expected auto, fp32, bf16"):
        dev.resolve_precision("fp16", torch.device("cpu"))


@pytest.mark.parametrize("visible", [0, 1, 4, 6])
def test_cuda_rng_states_restore_onto_the_devices_visible_now(monkeypatch, visible):
    """A run saved with 4 visible GPUs resumes with 1 (a Ray trial), none or more."""
    restored = {}
    monkeypatch.setattr(torch.cuda, "is_available", lambda: visible > 0)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: visible)
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda state, i: restored.__setitem__(i, state))
    saved = [torch.full((4,), k, dtype=torch.uint8) for k in range(4)]
    dev.restore_cuda_rng(saved)
    assert sorted(restored) == list(range(min(visible, 4)))
    assert all(torch.equal(restored[i], saved[i]) for i in restored)


@pytest.mark.parametrize("capability, expect", [((7, 0), "fp32"), ((7, 5), "fp32"), ((8, 0), "bf16"), ((9, 0), "bf16")])
def test_auto_precision_on_a_gpu_takes_bf16_only_from_ampere_on(monkeypatch, capability, expect):
    """V100 (7.0) and T4 (7.5) emulate bf16 (torch.cuda.is_bf16_supported() says True there): fp32."""
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: capability)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert dev.resolve_precision("auto", torch.device("cuda")) == expect


def test_metrics_reach_the_host_as_floats_in_one_copy():
    w = torch.tensor(2.0, requires_grad=True)
    metrics = {"a": w * 3, "b": 0.5, "c": torch.tensor(7, dtype=torch.long), "d": torch.ones(1, dtype=torch.bfloat16)}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "converting a tensor with requires_grad" warning
        out = dev.to_floats(metrics)
    assert out == {"a": 6.0, "b": 0.5, "c": 7.0, "d": 1.0} and all(type(v) is float for v in out.values())
    assert dev.to_floats({"x": 1}) == {"x": 1.0}


def test_compiling_keeps_inductor_s_cache_in_a_known_place_unless_told_otherwise(monkeypatch, tmp_path):
    monkeypatch.setattr(dev, "USER_INDUCTOR_CACHE", None)
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", "/tmp/torchinductor_root")  # what importing torch._dynamo sets
    dev.compiled(lambda x: x + 1, "a sum")
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(dev.INDUCTOR_CACHE)
    assert dev.INDUCTOR_CACHE.parts[-3:] == (".cache", "viewimag", "inductor")
    monkeypatch.setattr(dev, "USER_INDUCTOR_CACHE", str(tmp_path))  # set by the user before viewimag started
    dev.compiled(lambda x: x + 1, "a sum")
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(tmp_path)
