"""Bad study files get one clear error naming the field, before any work starts."""
import pytest

from compare_helpers import TINY
from refnlos.compare import StudyError, load_study, parse_study
from refnlos.compare.spec import tomllib


def _bad(tmp_path, old, new):
    assert old in TINY
    p = tmp_path / "s.toml"
    p.write_text(TINY.replace(old, new, 1))
    return p


@pytest.mark.parametrize("old,new,needle", [
    ('method = "fk"', 'method = "fkk"', "[[methods]] fkk: method: 'fkk' is not a built-in"),
    ('method = "fk"', 'method = "no_such_pkg.mod:f"', "cannot import module 'no_such_pkg.mod'"),
    ('method = "fk"', 'method = "user_methods:nope"', "has no attribute 'nope'"),
    ('builtin = "Rotated segment"', 'builtin = "Rotated segmnt"', "did you mean 'Rotated segment'"),
    ('builtin = "Rotated segment"', 'file = "missing.toml"', "scene file"),
    ("resolution = [24, 24]", "resolution = [24]", "[grid] resolution: [24] must be [nx, ny]"),
    ("resolution = [24, 24]", "resolution = [24, 1]", "need at least 2 x 2 voxels"),
    ("extent = [0.1, 1.15, -0.6, 0.6]", "extent = [1.15, 0.1, -0.6, 0.6]", "x1 > x0"),
    ("spads = 8", "spads = -8", "[capture] spads: -8 must be > 0"),
    ("spads = 8", "spadz = 8", "unknown field 'spadz' (did you mean 'spads'?)"),
    ('photons = ["none", 5e4]', 'photons = ["none", -5]', "[sensor] photons: -5 must be > 0"),
    ("delta_t_m = 0.012", 'delta_t_m = "fast"', "[capture] delta_t_m: 'fast' must be a number"),
    ('filter = "phasor"', 'filter = "phasr"', "did you mean 'phasor'"),
    ("n_bins = 220", 'n_bins = 220\nmode = "single"',
     "'fk' needs a capture mode in ('confocal',)"),
    ("separation_m = 0.3", "separation_m = 0.3\npatch_m = 0.5", "patch_m: 0.5 m must be smaller"),
    ("seeds = [0, 1]", "seeds = [0, 0]", "[study] seeds"),
])
def test_bad_study_files(tmp_path, old, new, needle, monkeypatch):
    import refnlos.api

    def no_work(*a, **k):
        raise AssertionError("work started before the study file was validated")

    monkeypatch.setattr(refnlos.api, "render", no_work)
    monkeypatch.setattr(refnlos.api, "reconstruct", no_work)
    p = _bad(tmp_path, old, new)
    with pytest.raises(StudyError) as e:
        load_study(p)
    msg = str(e.value)
    assert needle in msg, msg
    assert str(p) in msg and "\n" not in msg


def test_valid_study_counts_cells(tiny_study):
    st = load_study(tiny_study)
    # 2 scenes x 1 capture x 2 budgets x 1 jitter x 2 seeds x 3 methods
    assert st.n_cells == 24
    assert [s.id for s in st.scenes] == ["seg", "target"]
    assert st.scenes[1].info["targets"] == [(0.6, -0.15), (0.6, 0.15)]


def test_list_valued_family_parameters_expand(tmp_path):
    data = tomllib.loads(TINY.replace("separation_m = 0.3", "separation_m = [0.1, 0.2, 0.3]"))
    st = parse_study(data)
    assert [s.id for s in st.scenes][1:] == ["target separation_m=0.1",
                                             "target separation_m=0.2",
                                             "target separation_m=0.3"]


def test_cli_reports_study_errors(tmp_path, capsys):
    from refnlos.cli import main

    p = _bad(tmp_path, 'method = "fk"', 'method = "fkk"')
    assert main(["compare", str(p), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "refnlos compare: error:" in err and "'fkk'" in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("text,needle", [
    ('[dataset]\nfamily = "blobs"\ncount = 3\n', "[dataset] family: 'blobs' is not one of"),
    ('[dataset]\nfamily = "letter"\ncount = 0\n', "[dataset] count: 0 must be > 0"),
    ('[dataset]\nfamily = "letter"\ncount = 2\n[family]\nletter = "Q"\n', "letter: 'Q'"),
    ('[dataset]\nfamily = "letter"\ncount = 2\n[capture]\nspads = [8, 16]\n',
     "one capture condition"),
])
def test_bad_dataset_specs(tmp_path, text, needle):
    from refnlos.compare.dataset import load_dataset_spec

    p = tmp_path / "d.toml"
    p.write_text(text)
    with pytest.raises(StudyError) as e:
        load_dataset_spec(p)
    assert needle in str(e.value), str(e.value)


def test_option_aliases_are_accepted_and_canonicalised(tmp_path):
    """Every spelling refnlos.options accepts elsewhere is accepted here, stored canonically
    (so the cell ids do not depend on the spelling)."""
    txt = TINY.replace('filter = "phasor"', 'filter = "Phasor fields"\ncamera = "Confocal"')
    txt = txt.replace("n_bins = 220", 'n_bins = 220\nmode = "CONFOCAL"\nestimator = "Connect"')
    st = parse_study(tomllib.loads(txt))
    bp = dict(st.methods[0].params)
    assert bp["filter"] == "phasor" and bp["camera"] == "confocal"
    assert st.captures[0].mode == "confocal" and st.captures[0].estimator == "connect"


def test_entry_point_methods_resolve(monkeypatch):
    """A method named by an entry point of the group refnlos.methods resolves to its object;
    an unknown name lists the installed entry points."""
    import importlib.metadata as md

    import user_methods
    from refnlos.compare.methods import MethodError, resolve_method

    ep = md.EntryPoint(name="my-bp", value="user_methods:phasor_bp", group="refnlos.methods")

    def fake(**kw):
        assert kw == {"group": "refnlos.methods"}
        return [ep]

    monkeypatch.setattr(md, "entry_points", fake)
    assert resolve_method("my-bp") is user_methods.phasor_bp
    with pytest.raises(MethodError, match=r"installed: \['my-bp'\]"):
        resolve_method("other")
