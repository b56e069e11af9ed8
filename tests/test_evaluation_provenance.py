"""The code fingerprint every study record carries: blind to docstrings, comments and
layout, changed by any change to what the code does; the package's own is stable."""

from pathlib import Path

import pytest

from kneenav.evaluation.provenance import code_fingerprint, provenance, tree_fingerprint

CODE = '''"""A module."""

LIMIT = 0.75  # mm


def accept(rms):
    """Whether a fit may be used."""
    return rms <= LIMIT
'''


def _tree(tmp_path: Path, name: str, text: str) -> Path:
    root = tmp_path / name
    (root / "sub").mkdir(parents=True)
    (root / "sub" / "verdict.py").write_text(text)
    (root / "__init__.py").write_text("")
    return root


@pytest.mark.parametrize("edit", [
    lambda s: s.replace('"""Whether a fit may be used."""', '"""Whether to use it."""'),
    lambda s: s.replace("# mm", "# millimetres, the shaft-fit threshold"),
    lambda s: s.replace("LIMIT = 0.75", "LIMIT = (\n    0.75\n)"),
    lambda s: s.replace('"""A module."""\n', ""),
])
def test_an_edit_of_the_text_alone_keeps_the_fingerprint(tmp_path, edit):
    assert (tree_fingerprint(_tree(tmp_path, "a", CODE))
            == tree_fingerprint(_tree(tmp_path, "b", edit(CODE))))


@pytest.mark.parametrize("edit", [
    lambda s: s.replace("0.75", "0.80"),
    lambda s: s.replace("<=", "<"),
    lambda s: s + "\nEXTRA = 1\n",
])
def test_a_change_to_what_the_code_does_changes_it(tmp_path, edit):
    assert (tree_fingerprint(_tree(tmp_path, "a", CODE))
            != tree_fingerprint(_tree(tmp_path, "b", edit(CODE))))


def test_a_module_moved_or_added_changes_it(tmp_path):
    a = _tree(tmp_path, "a", CODE)
    b = _tree(tmp_path, "b", CODE)
    (b / "sub" / "verdict.py").rename(b / "sub" / "policy.py")
    assert tree_fingerprint(a) != tree_fingerprint(b)
    c = _tree(tmp_path, "c", CODE)
    (c / "more.py").write_text("X = 1\n")
    assert tree_fingerprint(a) != tree_fingerprint(c)


def test_every_record_names_the_package_code():
    import kneenav

    p = provenance()
    assert len(p["kneenav_code"]) == 16
    assert p["kneenav_code"] == code_fingerprint()
    assert code_fingerprint() == tree_fingerprint(Path(kneenav.__file__).resolve().parent)
