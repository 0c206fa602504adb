import pytest
from typer.testing import CliRunner

from headprep.cli import app

RUNNER = CliRunner()
STAGE_COMMANDS = ["clean", "render", "landmarks", "fit-flame", "sample", "skin-targets"]
ALL_COMMANDS = STAGE_COMMANDS + [
    "train",
    "run",
    "status",
    "generate",
    "animate",
    "fit-scan",
    "evaluate",
    "report",
    "demo",
    "manifest",
    "export",
    "config",
]


def test_help_lists_every_command():
    res = RUNNER.invoke(app, ["--help"])
    assert res.exit_code == 0
    for name in ALL_COMMANDS:
        assert name in res.output


@pytest.mark.parametrize("stage", STAGE_COMMANDS)
def test_stage_commands_take_the_common_options(stage):
    res = RUNNER.invoke(app, [stage, "--help"])
    assert res.exit_code == 0
    for opt in (
        "--config",
        "--manifest",
        "--cache",
        "--set",
        "--workers",
        "--shard",
        "--keep-going",
        "--force",
    ):
        assert opt in res.output


@pytest.mark.parametrize("cmd", ["generate", "animate", "fit-scan"])
def test_inference_commands_need_a_checkpoint(cmd):
    res = RUNNER.invoke(app, [cmd])
    assert res.exit_code == 2
    assert "--checkpoint" in res.output


def test_config_show_and_unknown_key():
    res = RUNNER.invoke(app, ["config", "show", "--config", "pipelines/demo.toml"])
    assert res.exit_code == 0 and "flame.source" in res.output
    res = RUNNER.invoke(app, ["config", "show", "--set", "render.nope=1"])
    assert res.exit_code == 2 and "[E401]" in res.output  # config errors are usage errors


def test_bad_shard_is_usage_error(tmp_path):
    (tmp_path / "m.csv").write_text("scan_id,mesh\n")
    res = RUNNER.invoke(
        app, ["run", "--manifest", str(tmp_path / "m.csv"), "--shard", "5/2", "--until", "render"]
    )
    assert res.exit_code in (1, 2)


def test_missing_manifest_is_coded(tmp_path):
    res = RUNNER.invoke(app, ["status", "--manifest", str(tmp_path / "nope.csv")])
    assert res.exit_code == 1 and "[E112]" in res.output


def test_manifest_glob_command(tmp_path, icosphere):
    d = tmp_path / "scans"
    d.mkdir()
    icosphere.export(d / "a.obj")
    out = tmp_path / "m.csv"
    res = RUNNER.invoke(app, ["manifest", "glob", str(d), "*.obj", "--unit", "mm", "--out", str(out)])
    assert res.exit_code == 0, res.output
    from headprep.scan.manifest import read_manifest

    m = read_manifest(out)
    assert [(r.scan_id, r.mesh, r.unit) for r in m.rows] == [("a", "a.obj", "mm")]
    assert m.resolve(m.rows[0]) == d / "a.obj"
