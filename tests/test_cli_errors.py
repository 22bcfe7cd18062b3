"""A failing ``incom`` command prints one line naming the problem (no traceback) and exits non-zero."""

import logging
import socket
import subprocess
import sys

import pytest
import torch

from incom import cli


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Fabricated inputs: an empty folder, a text file, a tiny LeRobot dataset and a saved tiny mlp policy."""
    from incom.policies import make_policy
    from incom.testing.lerobot import write_synthetic_dataset
    root = tmp_path_factory.mktemp("cli")
    (root / "empty").mkdir()
    (root / "notes.txt").write_text("not a demo, result or image")
    write_synthetic_dataset(root / "lerobot", lengths=[4, 4], action_dim=13, proprio_dim=6, depth=None,
                            cameras=("fetch_head", "fetch_hand"), image_size=16)
    make_policy("mlp", "tiny").save(root / "policy")
    return root


@pytest.fixture
def busy_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


@pytest.fixture(autouse=True)
def _keep_logging():
    """``incom serve`` configures root logging onto the captured stderr; later tests must not write to it."""
    handlers = list(logging.root.handlers)
    yield
    logging.root.handlers[:] = handlers


def run_cli(argv: list[str], capsys) -> tuple[int, str]:
    """(exit code, stderr) of ``incom argv`` run in this process; argparse's exits count as codes."""
    try:
        code = cli.main(argv)
    except SystemExit as e:
        code = e.code
    return code, capsys.readouterr().err


NOPE = "{r}/does-not-exist"
# (argv with {r} (the files folder) and {port} placeholders, text the last stderr line must contain)
CASES = {
    "train missing --data path": (["train", "--data", NOPE, "--out", "{r}/r", "--policy", "mlp"], NOPE),
    "train empty folder": (["train", "--data", "{r}/empty", "--out", "{r}/r", "--policy", "mlp"],
                           "{r}/empty: folder contains no .h5 files"),
    "train text file as demos": (["train", "--data", "{r}/notes.txt", "--out", "{r}/r", "--policy", "mlp"],
                                 "{r}/notes.txt: cannot open as HDF5"),
    "train unknown policy": (["train", "--data", "{r}/lerobot", "--out", "{r}/r", "--policy", "nopol"],
                             "unknown policy 'nopol'"),
    "train --set unknown key": (["train", "--data", "{r}/lerobot", "--out", "{r}/r", "--policy", "mlp",
                                 "--set", "nope=1"], "nope"),
    "train --set without =": (["train", "--data", "{r}/lerobot", "--out", "{r}/r", "--set", "hidden"],
                              "hidden"),
    "train --steps 0": (["train", "--data", "{r}/lerobot", "--out", "{r}/r", "--steps", "0"],
                        "--steps must be >= 1"),
    "train --steps not a number": (["train", "--out", "{r}/r", "--steps", "x"], "invalid int value: 'x'"),
    "train --out is a file": (["train", "--data", "{r}/lerobot", "--out", "{r}/notes.txt", "--policy", "mlp",
                               "--batch-size", "2", "--steps", "1", "--num-workers", "0"], "{r}/notes.txt"),
    "eval missing run": (["eval", "--run", NOPE, "--task", "close", "--device", "cpu"], NOPE),
    "eval empty run folder": (["eval", "--run", "{r}/empty", "--task", "close", "--device", "cpu"],
                              "{r}/empty is neither a saved policy"),
    "eval --device cuda": (["eval", "--run", "{r}/policy", "--task", "close", "--device", "cuda"],
                           "--device cuda"),
    "eval --device gpu": (["eval", "--run", "{r}/policy", "--task", "close", "--device", "gpu"],
                          "--device gpu: not a torch device"),
    "eval missing --heldout folder": (["eval", "--run", "{r}/policy", "--task", "close", "--device", "cpu",
                                       "--episodes", "1", "--seeds", "0", "--heldout", NOPE], NOPE),
    "eval text file as --heldout": (["eval", "--run", "{r}/policy", "--task", "close", "--device", "cpu",
                                     "--episodes", "1", "--seeds", "0", "--heldout", "{r}/notes.txt"],
                                    "{r}/notes.txt: cannot open as HDF5"),
    "eval --heldout-samples 0": (["eval", "--run", "{r}/policy", "--task", "close", "--device", "cpu",
                                  "--heldout", "{r}/lerobot", "--heldout-samples", "0"],
                                 "--heldout-samples must be >= 1"),
    "serve --device cuda": (["serve", "--run", "{r}/policy", "--device", "cuda"], "--device cuda"),
    "serve missing run": (["serve", "--run", NOPE, "--device", "cpu"], NOPE),
    "serve port in use": (["serve", "--run", "{r}/policy", "--device", "cpu", "--port", "{port}"],
                          "{port}): address already in use"),
    "serve port out of range": (["serve", "--run", "{r}/policy", "--device", "cpu", "--port", "70000"],
                                "serve: error: --port must be 0-65535 (0: any free port), got 70000"),
    "serve negative port": (["serve", "--run", "{r}/policy", "--device", "cpu", "--port", "-1"],
                            "--port must be 0-65535"),
    "bench latency --device cuda": (["bench", "latency", "--device", "cuda"], "--device cuda"),
    "bench unknown policy": (["bench", "train-step", "--policy", "nopol"], "unknown policy 'nopol'"),
    "bench missing --data": (["bench", "train-step", "--policy", "mlp", "--data", NOPE], NOPE),
    "bench --compile unknown": (["bench", "train-step", "--policy", "mlp", "--compile", "nope"],
                                "--compile nope: MLPPolicy has no such submodule (top level: "),
    "plot missing eval json": (["plot", "scale-weights", "--eval", NOPE], NOPE),
    "plot text file as results": (["plot", "success", "--results", "{r}/notes.txt"], "{r}/notes.txt"),
    "plot missing image": (["plot", "attention", "--preset", "tiny", "--image", NOPE], NOPE),
    "plot learning-curve --device cuda": (["plot", "learning-curve", "--curve", "x={r}/policy", "--heldout",
                                           "{r}/lerobot", "--device", "cuda"], "--device cuda"),
    "plot missing held-out folder": (["plot", "learning-curve", "--curve", "x={r}/policy", "--heldout", NOPE],
                                     NOPE),
    "collect --out is a file": (["collect", "--task", "close", "--episodes", "1", "--out", "{r}/notes.txt"],
                                "{r}/notes.txt"),
    "quickstart --out is a file": (["quickstart", "--out", "{r}/notes.txt"], "stage 'collect' failed"),
    "train without --data": (["train", "--out", "{r}/r"], "train: error: --data DIR"),  # named once
    "unknown command": (["bogus"], "invalid choice: 'bogus'"),
}


@pytest.mark.parametrize("name", CASES)
def test_failure_is_one_line_naming_the_problem(name, files, busy_port, capsys, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # --device cuda fails on any machine
    argv, needle = CASES[name]
    fill = {"r": files, "port": busy_port}
    code, err = run_cli([a.format(**fill) for a in argv], capsys)
    assert code not in (0, None), err
    assert "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("incom"), err
    assert needle.format(**fill) in last, err


def test_usage_errors_exit_2_and_user_errors_1(files, capsys):
    assert run_cli(["train", "--out", "x", "--steps", "many"], capsys)[0] == 2
    assert run_cli(["plot", "scale-weights", "--eval", str(files / "nope.json")], capsys)[0] == 1


def test_command_missing_dependencies_exits_2(monkeypatch, capsys):
    monkeypatch.setitem(cli.COMMANDS, "ghost", ("incom._no_such_module", "a command whose module is absent"))
    expected = "incom ghost: error: not available in this install (No module named 'incom._no_such_module')\n"
    assert run_cli(["ghost"], capsys) == (2, expected)


def test_device_check_runs_before_the_command(monkeypatch, files, capsys):
    import incom.evaluate
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(incom.evaluate, "main", lambda args: pytest.fail("the command ran"))
    argv = ["eval", "--run", str(files / "policy"), "--task", "close", "--device", "cuda:0"]
    code, err = run_cli(argv, capsys)
    assert code == 1 and "use --device cpu" in err


# (argv, module attribute the command reaches only after its arguments are checked)
CHECKED_FIRST = {
    "eval --heldout": (["eval", "--run", "{r}/policy", "--task", "close", "--device", "cpu",
                        "--heldout", NOPE], "incom.evaluate.evaluate"),
    "serve --port": (["serve", "--run", "{r}/policy", "--device", "cpu", "--port", "70000"],
                     "incom.serve.server.Policy.load"),
}


@pytest.mark.parametrize("name", CHECKED_FIRST)
def test_bad_argument_fails_before_the_work(name, files, monkeypatch, capsys):
    """A bad --heldout fails before the rollouts and a bad --port before the model loads, not at the end."""
    argv, work = CHECKED_FIRST[name]
    monkeypatch.setattr(work, lambda *a, **k: pytest.fail(f"{work} ran"))
    code, err = run_cli([a.format(r=files) for a in argv], capsys)
    assert code == 1 and argv[-1].format(r=files) in err.splitlines()[-1], err


@pytest.mark.parametrize("argv", [["--debug", "plot", "success", "--results", "{r}/nope.json"],
                                  ["plot", "success", "--results", "{r}/nope.json", "--debug"]])
def test_debug_flag_re_raises(argv, files):
    with pytest.raises(ValueError, match="nope.json"):
        cli.main([a.format(r=files) for a in argv])


def test_debug_stays_out_of_the_command_args():
    """``incom train`` saves its args and ``--resume`` compares them: a --debug rerun must still match."""
    args, debug = cli._parse(["--debug", "train", "--out", "run"])
    assert debug and "debug" not in vars(args) and args.out == "run"


def test_debug_env_re_raises(monkeypatch, files):
    monkeypatch.setenv("INCOM_DEBUG", "1")
    with pytest.raises(ValueError, match="nope.json"):
        cli.main(["plot", "success", "--results", str(files / "nope.json")])


def test_debug_prints_the_traceback(files):
    argv = [sys.executable, "-m", "incom", "--debug", "plot", "success", "--results", f"{files}/nope.json"]
    proc = subprocess.run(argv, check=False, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "Traceback" in proc.stderr and "nope.json" in proc.stderr.splitlines()[-1]


def test_ctrl_c_exits_130_quietly(monkeypatch, capsys):
    import incom.viz

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(incom.viz, "main", interrupted)
    assert run_cli(["plot", "success", "--results", "x.json"], capsys) == (130, "")


def test_unexpected_exception_is_one_line_with_its_type(monkeypatch, capsys):
    import incom.viz

    def broken(args):
        raise KeyError("layout")

    monkeypatch.setattr(incom.viz, "main", broken)
    code, err = run_cli(["plot", "success", "--results", "x.json"], capsys)
    expected = "incom plot: error: KeyError: 'layout' (likely a bug; --debug shows the traceback)"
    assert code == 1 and err.splitlines() == [expected]


HELP_SCRIPT = """
import sys
from incom.cli import main
try:
    main(["--help"])
except SystemExit:
    pass
print(sorted(m for m in ("torch", "websockets", "mani_skill") if m in sys.modules))
"""


def test_top_level_help_imports_no_torch():
    proc = subprocess.run([sys.executable, "-c", HELP_SCRIPT], check=False, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[-1] == "[]"
    assert all(name in proc.stdout for name in cli.COMMANDS)


def test_command_help_still_lists_its_options(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["train", "--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0 and "--batch-size" in out and "--debug" in out
