"""`vinejax design`: built-in studies, config type errors, early checks (issue 16).

Every bad-input case exits before the optimisation (most before any JAX work); one
real run of the built-in ``smoke`` study from a folder outside the checkout checks the
package data, the stderr phase lines of ``--quiet`` and the outputs."""

import json
from pathlib import Path

import pytest

from vinejax.cli import main

REPO = Path(__file__).parents[1]
STUDIES = sorted((REPO / "design").glob("*.toml"))


def _run(capsys, argv):
    rc = main(["design", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _one_line_error(rc, err, *needles):
    assert rc == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vinejax design: error: "), err
    for n in needles:
        assert n in lines[0], (n, lines[0])


# --- package data: the studies ship with the package and equal the repository's


def test_packaged_studies_equal_the_repository_ones():
    from vinejax.design.study import builtin_studies

    built = builtin_studies()
    assert STUDIES, "design/*.toml missing"
    for path in STUDIES:
        assert path.stem in built, f"{path.name} is not shipped in vinejax/design/studies/"
        assert built[path.stem].read_bytes() == path.read_bytes(), (
            f"vinejax/design/studies/{path.name} differs from design/{path.name}: copy it again"
        )
    assert "smoke" in built


def test_pyproject_ships_the_study_files():
    import tomllib

    cfg = tomllib.loads((REPO / "pyproject.toml").read_text())
    data = cfg["tool"]["setuptools"]["package-data"]["vinejax.design"]
    assert "studies/*.toml" in data


def test_every_builtin_study_loads():
    from vinejax.design.study import builtin_studies, find_study, load_study

    for name in builtin_studies():
        assert load_study(find_study(name)).name == name


@pytest.mark.parametrize(
    "config", ["study1_5mic_near_13db", "design/study1_5mic_near_13db.toml", "smoke"]
)
def test_config_lookup_works_outside_the_checkout(tmp_path, monkeypatch, config):
    from vinejax.commands.design import DEFAULT_CONFIG
    from vinejax.design.study import find_study, load_study

    monkeypatch.chdir(tmp_path)  # no design/ folder here
    path = find_study(config)
    assert path.is_file() and "studies" in path.parts
    assert load_study(path).name == Path(config).stem
    assert find_study(DEFAULT_CONFIG).is_file()


def test_a_local_file_wins_over_a_builtin(tmp_path, monkeypatch):
    from vinejax.design.study import find_study

    monkeypatch.chdir(tmp_path)
    (tmp_path / "smoke.toml").write_text('name = "mine"\n')
    assert find_study("smoke.toml") == Path("smoke.toml")
    assert "studies" in find_study("smoke").parts  # a bare name is the built-in


def test_unknown_config_lists_the_builtins(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    rc, _, err = _run(capsys, ["--config", "nope.toml"])
    _one_line_error(rc, err, "--config", "nope.toml", "does not exist", "smoke")


# --- every type error in a study file names the key and the file

_SMOKE = (REPO / "vinejax" / "design" / "studies" / "smoke.toml").read_text()


def _edit(text: str, table: str, line: str) -> str:
    """Set ``key = value`` (``line``) in ``[table]`` ('' = top level) of a study text."""
    key = line.split(" =")[0]
    out, current, done = [], "", False
    for ln in text.splitlines():
        if ln.startswith("["):
            if current == table and not done:
                out.append(line)
                done = True
            current = ln.strip("[] ").split("]")[0]
            out.append(ln)
            continue
        if current == table and ln.startswith(key + " ="):
            if not done:
                out.append(line)
                done = True
            continue
        out.append(ln)
    if not done:
        out.append(line) if current == table else out.insert(0, line)
    return "\n".join(out) + "\n"


@pytest.mark.parametrize(
    "table,line,needle",
    [
        ("path", 'n_mics = "five"', "[path] n_mics must be an integer; got 'five'"),
        ("path", "spacing = true", "[path] spacing must be a number"),
        ("path", "bounds = [1, 2]", "[path] bounds must be"),
        ("scenarios", "n_near = 4.5", "[scenarios] n_near must be an integer"),
        ("scenarios", "snr_db = [10.0]", "[scenarios] snr_db must be a list of 2"),
        ("scenarios", "noise = 3", "[scenarios] noise must be a string"),
        ("objective", 'band = "wide"', "[objective] band must be a list of 2"),
        ("objective", 'stages = ["a"]', "[objective] stages must be a list of integers"),
        ("optimizer", "steps = 1.5", "[optimizer] steps must be an integer"),
        ("optimizer", 'lr = "fast"', "[optimizer] lr must be a number"),
        ("optimizer", 'init = "circle"', "[optimizer] init must be a list of strings"),
        ("evaluation", 'n_val_near = "many"', "[evaluation] n_val_near must be an integer"),
        ("evaluation", "refine = 1", "[evaluation] refine must be true or false"),
        ("evaluation", "select_far_reference = 3", "[evaluation] select_far_reference must be"),
        ("", 'seed = "zero"', "top level seed must be an integer"),
    ],
)
def test_config_type_errors_name_the_key_and_the_file(tmp_path, capsys, table, line, needle):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(_edit(_SMOKE, table, line))
    rc, _, err = _run(capsys, ["--config", str(cfg), "--out", str(tmp_path / "o")])
    _one_line_error(rc, err, needle, "bad.toml")
    assert not (tmp_path / "o").exists()


def test_edit_helper_makes_valid_studies(tmp_path):
    import tomllib

    d = tomllib.loads(_edit(_SMOKE, "path", "n_mics = 4"))
    assert d["path"]["n_mics"] == 4 and d["name"] == "smoke"
    d = tomllib.loads(_edit(_SMOKE, "", "seed = 7"))
    assert d["seed"] == 7 and "seed" not in d["path"]
    d = tomllib.loads(_edit(_SMOKE, "evaluation", "refine = false"))
    assert d["evaluation"]["refine"] is False


@pytest.mark.parametrize(
    "text,needle",
    [
        ('name = "x"\npath = 3\n', "[path] must be a table"),
        ("name = 5\n", "top level name must be a string"),
        ('name = "x"\n[path\n', "not valid TOML"),
        ('name = "x"\n[path]\nn_mic = 5\n', "unknown path keys ['n_mic']"),
        ("[path]\nn_mics = 5\n", "needs a top-level 'name'"),
    ],
)
def test_malformed_study_files(tmp_path, capsys, text, needle):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    rc, _, err = _run(capsys, ["--config", str(cfg)])
    _one_line_error(rc, err, needle, "bad.toml")


def test_binary_study_file(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_bytes(b"\xff\xfe\x00garbage")
    rc, _, err = _run(capsys, ["--config", str(cfg)])
    _one_line_error(rc, err, "bad.toml")


def test_shipped_studies_still_pass_the_type_check():
    from vinejax.design.study import load_study

    for path in STUDIES:
        load_study(path)


# --- arguments checked before any work


@pytest.mark.parametrize("steps", ["0", "-1", "x", "1.5", "1000001"])
def test_bad_steps_is_an_argparse_error(capsys, steps):
    with pytest.raises(SystemExit) as exc:
        main(["design", "--config", "smoke", "--steps", steps])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "argument --steps" in err and "Traceback" not in err


def test_out_that_is_a_file_fails_before_the_optimisation(tmp_path, capsys):
    f = tmp_path / "taken"
    f.write_text("x")
    rc, out, err = _run(capsys, ["--config", "smoke", "--out", str(f)])
    _one_line_error(rc, err, "--out", "exists and is a file")
    assert out == ""


def test_out_under_an_unwritable_place(capsys):
    rc, _, err = _run(capsys, ["--config", "smoke", "--out", "/proc/vinejax/x"])
    _one_line_error(rc, err, "--out")


def test_steps_with_reevaluate(capsys):
    rc, _, err = _run(capsys, ["--config", "smoke", "--reevaluate", "--steps", "2"])
    _one_line_error(rc, err, "--steps has no effect with --reevaluate")


def test_help_names_the_builtins_and_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["design", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "smoke" in text and "(default study1_5mic_near_13db)" in text
    assert "phases are still named on stderr" in text


# --- one real run: built-in smoke study, outside the checkout, --quiet, then --reevaluate


def test_smoke_study_runs_from_anywhere_and_quiet_still_says_what_happens(
    tmp_path, monkeypatch, capsys
):
    """The suite's one real `vinejax design` run (compiling is most of its cost): every
    output, --quiet's phase lines, then `--reevaluate` reproducing the held-out table
    from best_path.json and keeping the optimisation record, and bad result folders."""
    monkeypatch.chdir(tmp_path)
    rc, out, err = _run(capsys, ["--config", "smoke", "--steps", "1", "--quiet"])
    assert rc == 0, err
    res = tmp_path / "design" / "results" / "smoke"
    for f in ("best_path.json", "history.json", "evaluation.md", "summary.json", "design.png"):
        assert (res / f).is_file(), f
    assert len(json.loads((res / "best_path.json").read_text())["mics"]) == 3
    # --quiet: no bar, but every phase is named on stderr, and stdout holds the results
    assert "optimising 1 starts x 1 steps" in err
    assert "step 1/1" in err
    assert "validating" in err and "held-out evaluation" in err
    assert "wrote" in err and "best_path.json" in err
    assert "held-out evaluation" in out and "optimisation" in out
    assert "[smoke]" not in out
    first = json.loads((res / "summary.json").read_text())
    assert set(first["paired"]) == {"linear", "double-linear", "circle", "sinusoid"}
    p = first["paired"]["linear"]["near_full"]
    assert p["n"] == 6 and p["se"] >= 0 and 0 <= p["p_no_gain"] <= 1
    assert "Paired held-out differences" in (res / "evaluation.md").read_text()

    # --reevaluate: both evaluate the positions as best_path.json stores them, so the same
    # table exactly; the optimisation record is kept
    rc, _, err = _run(capsys, ["--config", "smoke", "--out", str(res), "--reevaluate"])
    assert rc == 0, err
    again = json.loads((res / "summary.json").read_text())
    assert again["optimization_s"] == first["optimization_s"]
    assert again["selection"] == first["selection"]
    assert again["per_geometry"] == first["per_geometry"]
    assert again["paired"] == first["paired"]

    # bad input: an empty folder, another study's results
    rc, _, err = _run(capsys, ["--config", "smoke", "--out", str(tmp_path), "--reevaluate"])
    _one_line_error(rc, err, "best_path.json not found")
    other = tmp_path / "other.toml"
    other.write_text(_SMOKE.replace('name = "smoke"', 'name = "other"'))
    rc, _, err = _run(capsys, ["--config", str(other), "--out", str(res), "--reevaluate"])
    _one_line_error(rc, err, "belongs to study 'smoke'")


# --- ScenarioSpec: every bad value is a ValueError naming the field (library callers)


@pytest.mark.parametrize(
    "kw,name",
    [
        ({"n_near": "five"}, "n_near"),
        ({"n_near": float("nan")}, "n_near"),
        ({"n_far": True}, "n_far"),
        ({"mic_sigma": "x"}, "mic_sigma"),
        ({"noise_source_fraction": None}, "noise_source_fraction"),
        ({"diffuse_dim": "3"}, "diffuse_dim"),
        ({"noise_sources": [["a", "b"]]}, "noise_sources"),
        ({"sensor_noise_db": "x"}, "sensor_noise_db"),
        ({"sensor_noise_db": float("nan")}, "sensor_noise_db"),
    ],
)
def test_scenario_spec_names_the_bad_field(kw, name):
    from vinejax.design.scenarios import ScenarioSpec

    with pytest.raises(ValueError, match=name):
        ScenarioSpec(**kw)


@pytest.mark.parametrize(
    "d,name",
    [
        ({"snr_db": 13}, "snr_db"),
        ({"noise_sources": [1, 2]}, "noise_sources"),
        ([1], "table"),
    ],
)
def test_scenario_from_dict_names_the_bad_key(d, name):
    from vinejax.design.scenarios import ScenarioSpec

    with pytest.raises(ValueError, match=name):
        ScenarioSpec.from_dict(d)


# --- checks that used to fail only after the optimisation


@pytest.mark.parametrize(
    "table,line,needle",
    [
        ("objective", "near_resolution = 0.001", "[objective] near_extent"),
        ("evaluation", "near_resolution = 0.001", "[evaluation] near_extent"),
    ],
)
def test_grids_that_cannot_fit_are_refused_at_load(tmp_path, capsys, table, line, needle):
    cfg = tmp_path / "big.toml"
    cfg.write_text(_edit(_SMOKE, table, line))
    rc, _, err = _run(capsys, ["--config", str(cfg), "--out", str(tmp_path / "o")])
    _one_line_error(rc, err, needle, "coarser near_resolution", "big.toml")


def test_a_paper_preset_that_cannot_be_built_fails_before_the_optimisation(
    tmp_path, capsys, monkeypatch
):
    from vinejax.design import study as study_mod

    def no_optimize(*a, **k):
        raise AssertionError("the optimisation started")

    monkeypatch.setattr(study_mod, "optimize", no_optimize)
    real = study_mod.preset_positions

    def fake_preset(name, ps):
        if name == "sinusoid":
            raise ValueError("does not fit")
        return real(name, ps)

    monkeypatch.setattr(study_mod, "preset_positions", fake_preset)
    cfg = tmp_path / "s.toml"
    cfg.write_text(_SMOKE)
    rc, _, err = _run(capsys, ["--config", str(cfg), "--out", str(tmp_path / "o")])
    assert rc == 2 and "evaluation preset 'sinusoid' cannot be built" in err
    assert "Traceback" not in err
