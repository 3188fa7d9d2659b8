"""Run directories: atomic data-only files, checkpoint fallback, refused pickles and edited configs."""

import json
import os
import pickle
import random

import numpy as np
import pytest
import torch

from trainers import cli
from trainers.rundir import (
    RunDir,
    RunError,
    capture_rng,
    check_types,
    config_diff,
    load_tensors,
    read_json,
    restore_rng,
    save_tensors,
)


class _Payload:
    """Unpickling this writes a file: what a crafted checkpoint would do."""

    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (open, (self.target, "w"))


def test_crafted_pickle_is_refused_and_runs_nothing(tmp_path):
    target = tmp_path / "pwned"
    bad = tmp_path / "checkpoint.pt"
    torch.save({"x": _Payload(str(target))}, bad)
    with pytest.raises(RunError, match="refused"):
        load_tensors(bad)
    assert not target.exists()
    with open(tmp_path / "plain.pkl", "wb") as f:  # a bare pickle, not even a torch file
        pickle.dump({"x": _Payload(str(target))}, f)
    with pytest.raises(RunError):
        load_tensors(tmp_path / "plain.pkl")
    assert not target.exists()


@pytest.mark.parametrize("content", [b"", b"garbage\x00\x01", None])
def test_bad_tensor_files_give_one_line_naming_the_file(tmp_path, content):
    path = tmp_path / "checkpoint.pt"
    if content is None:  # truncated
        save_tensors(path, {"q": torch.arange(10000.0)})
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    else:
        path.write_bytes(content)
    with pytest.raises(RunError) as err:
        load_tensors(path)
    message = str(err.value)
    assert str(path) in message and "\n" not in message


@pytest.mark.parametrize("text", ["", "{\"a\": 1", "not json"])
def test_bad_json_names_the_file(tmp_path, text):
    path = tmp_path / "metrics.json"
    path.write_text(text)
    with pytest.raises(RunError, match="metrics.json"):
        read_json(path)


def test_start_refuses_a_non_empty_dir_unless_overwrite(tmp_path):
    run = RunDir.start(tmp_path / "r", {"a": 1})
    run.write_json("metrics.json", {"x": 1})
    with pytest.raises(RunError, match="--overwrite"):
        RunDir.start(tmp_path / "r", {"a": 2})
    assert read_json(tmp_path / "r" / "config.json") == {"a": 1}
    RunDir.start(tmp_path / "r", {"a": 2}, overwrite=True)
    assert read_json(tmp_path / "r" / "config.json") == {"a": 2}
    assert not (tmp_path / "r" / "metrics.json").exists()


def test_checkpoint_falls_back_to_the_previous_one(tmp_path, capsys):
    run = RunDir.start(tmp_path / "r", {"a": 1})
    run.save_checkpoint({"step": torch.tensor(1)})
    run.save_checkpoint({"step": torch.tensor(2)})
    assert int(run.load_checkpoint()["step"]) == 2
    run.file("checkpoint.pt").write_bytes(b"\x00" * 10)
    assert int(run.load_checkpoint()["step"]) == 1
    assert "previous checkpoint" in capsys.readouterr().err
    run.save_checkpoint({"step": torch.tensor(3)})  # the broken file is dropped, the intact one stays the fallback
    assert int(run.load_tensors("checkpoint.prev.pt")["step"]) == 1
    assert int(run.load_checkpoint()["step"]) == 3


def test_edited_config_is_refused_naming_the_key(tmp_path):
    run = RunDir.start(tmp_path / "r", {"env": {"obs_model": "radar"}, "episodes": 10, "log_every": 5})
    run.save_checkpoint({"step": torch.tensor(1)})
    cfg = read_json(run.file("config.json"))
    cfg["env"]["obs_model"] = "cartesian"
    run.write_json("config.json", cfg)
    with pytest.raises(RunError, match="env.obs_model"):
        run.load_checkpoint()
    cfg["env"]["obs_model"] = "radar"
    cfg["log_every"] = 2
    run.write_json("config.json", cfg)
    assert int(run.load_checkpoint(mutable=("log_every",))["step"]) == 1


def test_wrong_types_are_refused_naming_the_key(tmp_path):
    defaults = {"episodes": 10, "alpha": 0.1, "filter": "pf", "env": {"noise": 0.5}, "seeds": [1], "track": None}
    check_types({"episodes": 20, "alpha": 1, "filter": "kf", "env": {"noise": 2}, "seeds": [], "track": "x"},
                defaults, "cfg")
    for bad, key in (({"episodes": "ten"}, "episodes"), ({"episodes": 2.5}, "episodes"),
                     ({"env": {"noise": "big"}}, "env.noise"), ({"filter": 3}, "filter"), ({"env": 1}, "env")):
        with pytest.raises(RunError, match=key):
            check_types(bad, defaults, "cfg")
    run = RunDir.start(tmp_path / "r", {"episodes": "ten"})
    run.save_checkpoint({})
    with pytest.raises(RunError, match="episodes"):
        RunDir.resume(tmp_path / "r", defaults)


def test_config_diff_lists_dotted_keys():
    assert config_diff({"a": 1, "b": {"c": 2, "d": 3}}, {"a": 1, "b": {"c": 5}}) == ["b.c", "b.d"]


def test_rng_capture_restores_every_generator(tmp_path):
    gen = torch.Generator().manual_seed(5)
    torch.manual_seed(1)
    np.random.seed(2)  # noqa: NPY002
    random.seed(3)
    state = capture_rng({"env": gen})
    save_tensors(tmp_path / "rng.pt", state)
    first = (torch.rand(3), np.random.rand(3), random.random(), torch.rand(3, generator=gen))  # noqa: NPY002
    restore_rng(load_tensors(tmp_path / "rng.pt"), {"env": gen})
    again = (torch.rand(3), np.random.rand(3), random.random(), torch.rand(3, generator=gen))  # noqa: NPY002
    assert torch.equal(first[0], again[0]) and np.array_equal(first[1], again[1])
    assert first[2] == again[2] and torch.equal(first[3], again[3])


def test_cli_types_and_one_line_errors(capsys):
    import argparse

    assert cli.seed_int("7") == 7
    for bad in ("-1", str(2**31), "x"):
        with pytest.raises(argparse.ArgumentTypeError):
            cli.seed_int(bad)
    if not torch.cuda.is_available():
        with pytest.raises(argparse.ArgumentTypeError, match="CUDA is not available"):
            cli.device_arg("cuda")
    with pytest.raises(argparse.ArgumentTypeError):
        cli.device_arg("banana")
    parser = cli.OneLineParser(prog="prog")
    parser.add_argument("--threads", type=cli.non_negative_int, default=0)
    with pytest.raises(SystemExit) as exit_:
        parser.parse_args(["--threads", "-1"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--threads" in err and "'-1'" in err


def test_yaml_file_type(tmp_path):
    import argparse

    good, broken = tmp_path / "a.yaml", tmp_path / "b.yaml"
    good.write_text("alpha: 0.1\n")
    broken.write_text("alpha: [0.1\n")
    assert cli.yaml_file(str(good)) == {"alpha": 0.1}
    with pytest.raises(argparse.ArgumentTypeError, match="not valid YAML"):
        cli.yaml_file(str(broken))


def test_writable_dir_refuses_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(SystemExit) as exit_:
        cli.writable_dir(f, "prog")
    assert exit_.value.code == 2 and "is a file" in capsys.readouterr().err


def test_json_is_atomic_and_writes_undefined_numbers_as_null(tmp_path):
    from trainers.rundir import write_json

    write_json(tmp_path / "m.json", {"a": 1, "b": [float("nan"), 2.0], "c": {"d": float("-inf")}})
    assert json.loads((tmp_path / "m.json").read_text()) == {"a": 1, "b": [None, 2.0], "c": {"d": None}}
    with pytest.raises(TypeError):
        write_json(tmp_path / "m.json", {"a": object()})
    assert json.loads((tmp_path / "m.json").read_text())["a"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["m.json"]
    assert os.path.getsize(tmp_path / "m.json") > 0


def test_random_bytes_of_every_kind_give_one_line_naming_the_file(tmp_path):
    # Garbage fails inside torch's data-only unpickler in many ways (IndexError, UnicodeDecodeError, an empty
    # pop...): each must be the one-line error, never a traceback. 200 blobs hit at least 4 kinds on torch 2.13.
    rng = random.Random(0)
    path = tmp_path / "checkpoint.pt"
    kinds = set()
    for _ in range(200):
        path.write_bytes(bytes(rng.getrandbits(8) for _ in range(500)))
        with pytest.raises(RunError) as err:
            load_tensors(path)
        message = str(err.value)
        assert message.startswith(f"{path}: ") and "\n" not in message
        kinds.add(message.split("corrupt: ", 1)[-1][:20] if "corrupt: " in message else "refused")
    assert len(kinds) >= 4
