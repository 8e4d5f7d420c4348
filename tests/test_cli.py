"""The ``facejax`` command: bad arguments are refused at parse time, before any work starts."""

import types

import pytest

from facejax import cli, demo
from facejax.data.synthfaces import database as sfdb


@pytest.fixture
def no_work(monkeypatch):
    """Make every entry point into real work fail the test if it is called."""
    def forbidden(*args, **kwargs):
        pytest.fail(f"work started for bad arguments: {args} {kwargs}")
    for mod, name in ((demo, "run"), (sfdb, "build_database"), (sfdb, "default_database"), (sfdb, "load_database")):
        monkeypatch.setattr(mod, name, forbidden)


@pytest.mark.parametrize("argv, flag", [
    (["demo", "--steps", "-5"], "--steps"),
    (["demo", "--steps", "0"], "--steps"),
    (["demo", "--steps", "ten"], "--steps"),
    (["demo", "--identities", "1"], "--identities"),
    (["demo", "--out", ""], "--out"),
    (["demo", "--face-model", "sfdb"], "--face-model"),
    (["generate", "--identities", "0"], "--identities"),
    (["generate", "--sequences", "-1"], "--sequences"),
    (["generate", "--seed", "-3"], "--seed"),
    (["generate", "--seed", "1.5"], "--seed"),
    (["generate", "--resolution", "7k"], "--resolution"),
    (["generate", "--resolution", "5000"], "--resolution"),
    (["generate", "--overwrite"], "--overwrite"),                      # the cached default is never replaced
])
def test_bad_arguments_exit_2_naming_the_flag_before_any_work(argv, flag, no_work, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}" in err and "usage: facejax" in err
    assert "expected" in err or "needs" in err                          # and the expected form


def test_generate_passes_validated_arguments_and_overwrite(monkeypatch, tmp_path, capsys):
    calls = []

    def build_database(cfg, out, **kw):
        calls.append((cfg, out, kw))
        return tmp_path

    monkeypatch.setattr(sfdb, "build_database", build_database)
    monkeypatch.setattr(sfdb, "load_database", lambda path: types.SimpleNamespace(
        path=path, verts=types.SimpleNamespace(shape=(1, 24, 5016, 3)), n_sequences=0))
    for extra, overwrite in (([], False), (["--overwrite"], True)):
        assert cli.main(["generate", "--out", str(tmp_path), "--identities", "1", "--sequences", "0",
                         "--seed", "0", "--resolution", "50k", *extra]) == 0
        cfg, out, kw = calls[-1]
        assert (cfg.n_identities, cfg.n_validation, cfg.n_sequences, cfg.seed, cfg.resolution) == (1, 0, 0, 0, "50k")
        assert out == str(tmp_path) and kw == {"overwrite": overwrite}
    assert str(tmp_path) in capsys.readouterr().out


def test_demo_passes_validated_arguments(monkeypatch, capsys):
    seen = []
    monkeypatch.setattr(demo, "run", lambda out, **kw: seen.append((out, kw)) or {"ok": True})
    assert cli.main(["demo", "--out", "x", "--identities", "2", "--steps", "1"]) == 0
    assert seen == [("x", {"n_identities": 2, "steps": 1, "face_model": "ict"})]
    assert cli.main(["demo", "--face-model", "synthfaces"]) == 0
    assert seen[-1] == ("out/demo", {"n_identities": 8, "steps": 300, "face_model": "synthfaces"})
