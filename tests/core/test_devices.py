"""Device selection: ``--device auto|cpu|cuda[:N]|mps`` on every command, refused at once (exit 2, one
line naming the device and why) when this machine does not have it; encoder precision rules."""

from __future__ import annotations

import pytest
import torch

from stereopatch.core.device import DeviceError, encoder_autocast_dtype, local_device, precision_name, resolve_device, to_device

HAS_CUDA = torch.cuda.is_available()
HAS_MPS = bool(getattr(torch.backends, "mps", None) and torch.backends.mps.is_available())
MISSING = "cuda:99"  # no machine this runs on has a hundred GPUs


def test_resolve_device_names_what_exists():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(" CPU ") == torch.device("cpu")
    auto = resolve_device("auto")
    assert auto == (torch.device("cuda", 0) if HAS_CUDA else torch.device("mps") if HAS_MPS else torch.device("cpu"))
    assert resolve_device(None) == auto
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    if HAS_CUDA:
        assert resolve_device("cuda") == torch.device("cuda", 0)


def test_unavailable_or_unknown_devices_are_refused_with_the_reason():
    with pytest.raises(DeviceError, match=r"'cuda:99' is not available") as ei:
        resolve_device(MISSING)
    assert ("CUDA device(s) visible" if HAS_CUDA else "--device cpu") in str(ei.value)
    if not HAS_CUDA:
        with pytest.raises(DeviceError, match="no CUDA support|no CUDA GPU is visible"):
            resolve_device("cuda")
    if not HAS_MPS:
        with pytest.raises(DeviceError, match="MPS needs Apple silicon"):
            resolve_device("mps")
    with pytest.raises(DeviceError, match="unknown device 'tpu'; use auto, cpu, cuda, cuda:N or mps"):
        resolve_device("tpu")
    with pytest.raises(DeviceError, match="index must be a number"):
        resolve_device("cuda:x")
    assert issubclass(DeviceError, ValueError)


def test_local_device_of_a_data_parallel_worker():
    assert local_device("cpu", 1) == torch.device("cpu")
    if HAS_CUDA:
        assert local_device("cuda", 0) == torch.device("cuda", 0)


def test_encoder_precision_rules():
    cpu = torch.device("cpu")
    assert encoder_autocast_dtype(cpu, "auto") is None  # float32 on the CPU
    assert encoder_autocast_dtype(cpu, "float32") is None
    assert encoder_autocast_dtype(cpu, "bfloat16") is torch.bfloat16
    assert encoder_autocast_dtype("cuda", "float32") is None  # exactness checks turn autocast off
    with pytest.raises(ValueError, match="unknown encoder precision 'int8'"):
        encoder_autocast_dtype(cpu, "int8")
    assert precision_name(None) == "float32" and precision_name(torch.bfloat16) == "bfloat16"
    if HAS_CUDA:
        want = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        assert encoder_autocast_dtype("cuda", "auto") is want


def test_to_device_moves_nested_batches():
    b = {"a": torch.ones(2), "b": [torch.zeros(1), 3], "c": {"d": torch.arange(3)}}
    out = to_device(b, torch.device("cpu"))
    assert out["a"] is b["a"] and out["b"][1] == 3 and torch.equal(out["c"]["d"], torch.arange(3))


def _stereopatch(argv):
    from stereopatch.cli import main

    return main(argv)


def _workbench(argv):
    from workbench.cli import main

    return main(argv)


# every command that runs a model; data paths do not exist: the device must be refused first
COMMANDS = [
    (_stereopatch, ["train", "--data", "/nonexistent", "--out", "/nonexistent/run"]),
    (_stereopatch, ["features", "--policy", "/nonexistent", "--episodes", "/nonexistent"]),
    (_workbench, ["depth-edit", "--policy", "/nonexistent", "--episodes", "/nonexistent"]),
    (_workbench, ["deletion", "--policy", "/nonexistent", "--episodes", "/nonexistent"]),
    (_workbench, ["probe-study", "--policy", "/nonexistent", "--episodes", "/nonexistent", "--out", "/nonexistent/o"]),
    (_workbench, ["serve", "--policy", "/nonexistent", "--episodes", "/nonexistent"]),
    (_workbench, ["attention", "--policy", "/nonexistent", "--episodes", "/nonexistent"]),
    (_workbench, ["saliency", "--policy", "/nonexistent", "--episodes", "/nonexistent"]),
    (_workbench, ["support", "--policy", "/nonexistent", "--episodes", "/nonexistent", "--box", "0", "0", "1", "1"]),
    (_workbench, ["swap", "--policy", "/nonexistent", "--episodes", "/nonexistent"]),
    (_workbench, ["profile", "--policy", "/nonexistent"]),
    (_stereopatch, ["eval", "--policy", "/nonexistent", "--episodes", "2"]),
    (_workbench, ["rollout", "--policy", "/nonexistent"]),
    (_workbench, ["shadow", "--policy", "/nonexistent"]),
    (_workbench, ["closed-loop-probe", "--policy", "/nonexistent", "--out", "/nonexistent/o"]),
    (_workbench, ["policy", "check", "--policy", "/nonexistent", "--env", "sim:pick_place"]),
]


def _words(argv):  # the command's own words ("policy check"), before its first option
    return [a for a in argv[:2] if not a.startswith("-")][: 2 if len(argv) > 1 and not argv[1].startswith("-") else 1]


@pytest.mark.parametrize("run,argv", COMMANDS, ids=[" ".join(a[:1]) for _, a in COMMANDS])
def test_every_command_refuses_an_unavailable_device(run, argv, capsys):
    rc = run([*argv, "--device", MISSING])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert f"device '{MISSING}' is not available" in err
    assert "Traceback" not in err and "nonexistent" not in err


@pytest.mark.parametrize("run,argv", COMMANDS, ids=[" ".join(a[:1]) for _, a in COMMANDS])
def test_every_command_documents_device(run, argv, capsys):
    with pytest.raises(SystemExit) as ei:
        run([*_words(argv), "--help"])
    assert ei.value.code == 0
    out = capsys.readouterr().out
    assert "--device" in out and "cuda:N" in out


# commands that take no --device, each with the reason; every other command must take one
NO_DEVICE = {
    "stereopatch presets": "prints configurations",
    "stereopatch collect": "runs the scripted experts in the simulator (no policy)",
    "stereopatch episodes info": "reads episode files",
    "stereopatch import": "converts files",
    "stereopatch export": "converts files",
    "stereopatch checkpoint info": "reads a checkpoint's files without building the model",
    "stereopatch study status": "reads a study folder",
    "stereopatch study report": "reads a study folder",
    "stereopatch study run": "each cell is placed by its resources: a training cell given a GPU trains on cuda",
    "stereopatch study positions": "replays evaluation episodes on the CPU at one thread, as the campaign it mirrors",
    "stereopatch task-check": "linear probes on the compact preset's frozen features (CPU)",
    "workbench version": "prints versions",
    "workbench demo": "the compact preset's one-frame demo (CPU)",
    "workbench bridge": "serves a robot driver; the policy runs on the other side (workbench rollout --device)",
    "workbench policy serve-lerobot": "its --device is LeRobot's torch device in .venv-lerobot, checked by the server there",
}


def _leaves(table, prefix=()):
    for k, v in table.items():
        yield from _leaves(v, prefix + (k,)) if isinstance(v, dict) else [" ".join(prefix + (k,))]


def test_every_command_is_classified_and_model_commands_take_device():
    """A new command fails this until it either takes --device (and refuses a missing one) or is
    listed above with the reason it needs none."""
    from stereopatch.cli import COMMANDS as S
    from workbench.cli import COMMANDS as W

    every = {f"stereopatch {c}" for c in _leaves(S)} | {f"workbench {c}" for c in _leaves(W)}
    checked = {f"{'stereopatch' if run is _stereopatch else 'workbench'} {' '.join(_words(argv))}" for run, argv in COMMANDS}
    assert not set(NO_DEVICE) - every, "listed commands that do not exist"
    assert every - set(NO_DEVICE) == checked, "commands neither checked for --device nor listed in NO_DEVICE"
