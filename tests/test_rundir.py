"""Run directories: atomic data-only files, checkpoint fallback (for a damaged file and for one of the wrong
structure), refused pickles in our own words, edited configs, the one-writer lock (real processes racing),
stale temporary files, schemas, the memory check, the thread bound and Ctrl-C's one line."""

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


# ---- one writer per run directory ------------------------------------------------------------------
def _race(directory, who, ready, done, results):
    """One of two writers started together on ``directory``: lock, write the run's first and last files."""
    from trainers import rundir

    ready.wait()
    try:
        with rundir.RunLock(directory):
            RunDir.start(directory, {"who": who}, overwrite=True)
            done.wait()  # the other writer tries while this one holds the directory
            RunDir(directory).write_json("metrics.json", {"who": who})
        results.put((who, os.getpid(), "wrote"))
    except RunError as exc:
        done.wait()
        results.put((who, os.getpid(), str(exc)))


def test_two_writers_started_together_one_is_refused_naming_the_other(tmp_path):
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    ready, done, results = ctx.Barrier(2), ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=_race, args=(tmp_path / "run", who, ready, done, results)) for who in (1, 2)]
    for p in procs:
        p.start()
    got = sorted(results.get(timeout=60) for _ in procs)
    for p in procs:
        p.join(timeout=60)
    wrote = [g for g in got if g[2] == "wrote"]
    refused = [g for g in got if g[2] != "wrote"]
    assert len(wrote) == 1 and len(refused) == 1, got
    assert f"pid {wrote[0][1]}" in refused[0][2] and "\n" not in refused[0][2]
    # the directory holds one run's files, both from the writer that held it
    assert read_json(tmp_path / "run" / "config.json") == read_json(tmp_path / "run" / "metrics.json") == {
        "who": wrote[0][0]}


def test_the_lock_is_released_on_any_exit_and_a_killed_holders_lock_is_taken_over(tmp_path):
    from tests.cli_exit import lock_held_elsewhere
    from trainers import rundir

    with pytest.raises(RuntimeError), rundir.RunLock(tmp_path):
        raise RuntimeError("the run failed")
    assert not (tmp_path / rundir.LOCK).exists()  # released and removed
    with lock_held_elsewhere(tmp_path) as child:
        with pytest.raises(rundir.RunBusy, match=f"pid {child.pid}"):
            rundir.RunLock(tmp_path).acquire()
        assert (tmp_path / rundir.LOCK).read_text().strip() == str(child.pid)
        child.kill()
        child.wait()
        assert (tmp_path / rundir.LOCK).exists()  # a killed holder leaves its file, unlocked
        with rundir.RunLock(tmp_path) as lock:
            assert lock.held and (tmp_path / rundir.LOCK).read_text().strip() == str(os.getpid())


def test_stale_temp_files_of_dead_writers_are_removed_when_the_lock_is_taken(tmp_path):
    import subprocess
    import sys
    import time

    from trainers import rundir

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    stale = tmp_path / f".checkpoint.pt.{dead_pid}.tmp"  # its writer is gone
    reused = tmp_path / f".config.json.{os.getpid()}.tmp"  # a live pid, but older than this process: pid reused
    live = tmp_path / f".metrics.json.{os.getpid()}.tmp"  # a write of this live process, now
    for path in (stale, reused, live):
        path.write_bytes(b"half a file")
    os.utime(reused, (time.time() - 3600, rundir.PROCESS_START - 60))
    (tmp_path / "checkpoint.pt").write_bytes(b"kept")
    with rundir.RunLock(tmp_path):
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
            [live.name, "checkpoint.pt", rundir.LOCK])


def test_a_read_only_directory_is_refused_before_anything_runs(tmp_path, monkeypatch):
    from trainers import rundir

    run = RunDir.start(tmp_path / "r", {"a": 1})
    run.save_checkpoint({"step": torch.tensor(1)})
    if os.geteuid() != 0:  # root writes anywhere: then only the permission check can be seen failing
        os.chmod(run.path, 0o500)
        try:
            with pytest.raises(RunError, match="read-only"):
                RunDir.resume(run.path)
        finally:
            os.chmod(run.path, 0o700)
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if mode & os.W_OK else real_access(p, mode, **kw))
    with pytest.raises(RunError, match=f"{run.path}: read-only"):
        RunDir.resume(run.path)
    monkeypatch.undo()

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("builtins.open", full_disk)  # the real test write fails
    with pytest.raises(RunError, match="No space left"):
        rundir.check_writable(run.path)


# ---- checkpoints that load but are not checkpoints, and what the refusal says ---------------------------
def test_a_loadable_file_that_is_not_a_checkpoint_falls_back_to_the_previous(tmp_path, capsys):
    from trainers import rundir

    schema = rundir.Record({"step": rundir.Tensor(torch.long, ())})
    run = RunDir.start(tmp_path / "r", {"a": 1})
    run.save_checkpoint({"step": torch.tensor(1)})
    run.save_checkpoint({"step": torch.tensor(2)})
    config = read_json(run.file("config.json"))
    for wrong in ([1, 2, 3], {"x": 1}, {"config": config, "step": "two"}, {"config": config, "step": torch.zeros(3)},
                  {"config": config, "step": torch.tensor(2), "extra": 1}):
        torch.save(wrong, run.file("checkpoint.pt"))  # a valid torch file of the wrong structure
        assert int(run.load_checkpoint(schema=schema)["step"]) == 1
        err = capsys.readouterr().err
        assert "checkpoint.pt" in err and "previous checkpoint" in err and len(err.strip().splitlines()) == 1

    def only_step_1(state):  # what a trainer's check does: raise for a state the run cannot use
        if int(state["step"]) != 1:
            raise ValueError(f"step {int(state['step'])} is not one of this run")

    save_tensors(run.file("checkpoint.pt"), {"config": config, "step": torch.tensor(2)})
    assert int(run.load_checkpoint(schema=schema, check=only_step_1)["step"]) == 1
    assert "step 2 is not one of this run" in capsys.readouterr().err
    torch.save({"config": config, "step": "x"}, run.file("checkpoint.prev.pt"))  # neither is usable: one line
    with pytest.raises(RunError, match="checkpoint.prev.pt") as err:
        run.load_checkpoint(schema=schema, check=only_step_1)
    assert "\n" not in str(err.value)


def test_the_refusal_of_an_unsafe_checkpoint_gives_no_advice_to_load_it_unsafely(tmp_path):
    target = tmp_path / "pwned"
    bad = tmp_path / "checkpoint.pt"
    torch.save({"x": _Payload(str(target))}, bad)
    with pytest.raises(RunError) as err:
        load_tensors(bad)
    message = str(err.value)
    assert "refused" in message and "no checkpoint of this project holds one" in message
    for advice in ("weights_only", "can still be loaded", "trust"):  # torch's way round the refusal: never ours
        assert advice not in message
    assert not target.exists()


# ---- schemas ----------------------------------------------------------------------------------------
def test_a_schema_names_the_file_the_key_and_what_was_expected():
    from trainers import rundir

    schema = rundir.Record({"episodes": rundir.Int(1, 10), "alpha": rundir.Float(0, 1, lo_open=True),
                            "env": rundir.Record({"model": rundir.OneOf("radar", "cartesian")}),
                            "hidden": rundir.ListOf(rundir.Int(1), min_len=1), "q": rundir.Tensor(torch.float64, (2,)),
                            "track": rundir.Nullable(rundir.Str())}, name="a run of X")
    good = {"episodes": 3, "alpha": 1, "env": {"model": "radar"}, "hidden": [4],
            "q": torch.zeros(2, dtype=torch.float64), "track": None}
    assert rundir.validate(good, schema, "f.json") is good
    for bad, words in (({**good, "episodes": 11}, ["'episodes'", "11", "[1, 10]"]),
                       ({**good, "episodes": True}, ["'episodes'", "true"]),
                       ({**good, "episodes": 2.0}, ["'episodes'"]),
                       ({**good, "alpha": 0}, ["'alpha'", "(0, 1]"]), ({**good, "alpha": float("nan")}, ["'alpha'"]),
                       ({**good, "env": {"model": "sonar"}}, ["'env.model'", '"sonar"']),
                       ({**good, "hidden": [4, "--seed=7"]}, ["'hidden[1]'", "--seed=7"]),
                       ({**good, "q": torch.zeros(3)}, ["'q'", "float32", "[3]"]),
                       ({k: v for k, v in good.items() if k != "episodes"}, ["'episodes'", "missing"]),
                       ({**good, "extra": 1}, ["unknown key 'extra'"]),
                       ({"neat": {}, "seed": 1}, ["not a run of X", "'episodes'", "'neat'"]),
                       ([1], ["f.json", "a run of X"])):
        with pytest.raises(RunError) as err:
            rundir.validate(bad, schema, "f.json")
        message = str(err.value)
        assert message.startswith("f.json") and "\n" not in message and all(w in message for w in words), message
    rundir.validate({"env": {}}, schema, "--config", partial=True)  # a --config file sets some keys


# ---- the memory a run needs, threads, Ctrl-C ---------------------------------------------------------------
def test_memory_check_names_the_biggest_part_with_its_counts():
    cli.check_memory({"small": 10, "big: num_envs 4 x 100": 400}, available=1000)
    with pytest.raises(ValueError) as err:
        cli.check_memory({"small": 10, "big: num_envs 2147483647 x 256 bytes": 2147483647 * 256}, available=10**9)
    message = str(err.value)
    assert "num_envs 2147483647" in message and "550 GB" in message and "1 GB" in message
    assert cli.available_memory() is None or cli.available_memory() > 0


def test_threads_are_at_most_the_machines_cores():
    import argparse

    assert cli.thread_count("0") == 0 and cli.thread_count(str(os.cpu_count())) == os.cpu_count()
    with pytest.raises(argparse.ArgumentTypeError, match="10000"):
        cli.thread_count("10000")


def test_ctrl_c_is_one_line_naming_the_checkpoint_and_the_resume_command_exit_130(tmp_path, capsys):
    run = RunDir.start(tmp_path / "my run", {"a": 1})

    def interrupted_before_a_checkpoint():
        raise cli.interrupted("python -m trainers.x", run.path)

    with pytest.raises(SystemExit) as info:
        cli.entry(interrupted_before_a_checkpoint, "python -m trainers.x")
    err = capsys.readouterr().err.strip().splitlines()
    assert info.value.code == 130 and len(err) == 1 and "--overwrite" in err[0] and "nothing to resume" in err[0]
    run.save_checkpoint({"step": torch.tensor(1)})
    with pytest.raises(SystemExit) as info:
        cli.entry(interrupted_before_a_checkpoint, "python -m trainers.x")
    err = capsys.readouterr().err.strip().splitlines()
    assert info.value.code == 130 and len(err) == 1
    assert err[0].startswith("python -m trainers.x: interrupted: ")
    assert str(run.file("checkpoint.pt")) in err[0] and f"python -m trainers.x --resume '{run.path}'" in err[0]

    def plain_ctrl_c():
        raise KeyboardInterrupt

    with pytest.raises(SystemExit) as info:
        cli.entry(plain_ctrl_c, "python -m trainers.x")
    assert info.value.code == 130 and len(capsys.readouterr().err.strip().splitlines()) == 1
