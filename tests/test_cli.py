"""The `drc` command refuses bad input with a message that names the field or file."""

import sys

import pytest

from drc.cli import main


def run(args, capsys):
    code = main(args)
    return code, capsys.readouterr().err


def test_unknown_backend_lists_the_known_ones(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[sim]\nbackend = "mujoco"\n')
    code, err = run(
        ["generate", "--config", str(cfg), "--backend", "bullet", "--out", str(tmp_path / "d")],
        capsys,
    )
    assert code == 2 and "sim.backend 'bullet' is not known; known: mujoco, drake, warp" in err
    assert not (tmp_path / "d").exists()  # nothing written


def test_misspelled_and_out_of_range_fields(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[generate]\nepisodez = 3\n[policy]\nmax_steps = 0\n")
    code, err = run(["generate", "--config", str(cfg)], capsys)
    assert code == 2
    assert "unknown config field `generate.episodez` (did you mean `generate.episodes`?)" in err
    assert "`policy.max_steps` = 0" in err and "ge 2" in err


def test_malformed_toml_and_missing_dataset(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[sim\n")
    code, err = run(["generate", "--config", str(cfg)], capsys)
    assert code == 2 and "not valid TOML" in err
    code, err = run(["inspect", str(tmp_path)], capsys)
    assert code == 2 and "not a drc dataset" in err


def test_importing_the_cli_loads_no_simulator_or_torch():
    import subprocess

    code = (
        "import sys, drc.cli; drc.cli.build_parser(); "
        "bad = [m for m in ('mujoco', 'pydrake', 'warp', 'newton', 'torch', 'cvxpy', 'ray') "
        "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


@pytest.mark.parametrize(
    "command",
    [
        "generate",
        "train",
        "evaluate",
        "agree",
        "calibrate",
        "crossval",
        "track",
        "cqp",
        "inspect",
        "render",
        "export",
        "quickstart",
    ],
)
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
