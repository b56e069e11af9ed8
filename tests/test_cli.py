"""The kneenav command: register, demo, and how user mistakes are reported."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from kneenav import RegistrationResult
from kneenav import transforms as tf
from kneenav.cli import main
from kneenav.io import write_points


def _points(atlas_surface, distal_faces, tmp_path, shift=(1.0, 2.0, 1.0)):
    P = atlas_surface.sample(300, np.random.default_rng(0), distal_faces)
    path = tmp_path / "stylus.csv"
    write_points(path, P + np.asarray(shift))
    return P, path


def test_register_without_a_start_is_rejected(atlas_surface, distal_faces, tmp_path, femur_dir,
                                             capsys):
    """Issue 8.4: a start-less registration runs but is never accepted (exit 1, reasons)."""
    P, path = _points(atlas_surface, distal_faces, tmp_path)
    out = tmp_path / "r.json"
    rc = main(["register", str(path), "--atlas", str(femur_dir / "LHDL_CT_femur_r.ply"),
               "--model", "rigid", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 1 and "rigid" in text and "RMS mm" in text and "verdict: REJECT" in text
    d = json.loads(out.read_text())
    assert d["verdict"]["status"] == "rejected" and d["start_source"] == "none"
    assert any("no start pose" in r for r in d["verdict"]["reasons"])
    r = RegistrationResult.from_dict(d["stages"][0]["result"])
    np.testing.assert_allclose(r.transform[:3, 3], [-1, -2, -1], atol=0.05)


def test_register_from_digitized_landmarks(atlas_surface, distal_faces, tmp_path, capsys):
    """--landmarks: the method's initial alignment in the tracker frame, then accepted."""
    import kneenav
    from kneenav.anatomy.files import write_landmarks

    atlas = kneenav.load_default_atlas()
    G = tf.perturbation(np.random.default_rng(4), np.zeros(3), 70.0, 200.0)  # atlas -> tracker
    P = atlas.surface.sample(400, np.random.default_rng(5), distal_faces)
    write_points(tmp_path / "p.csv", tf.apply(G, P))
    write_landmarks(atlas.landmarks.transformed(G), tmp_path / "lm.json")
    out = tmp_path / "m.json"
    rc = main(["register", str(tmp_path / "p.csv"), "--landmarks", str(tmp_path / "lm.json"),
               "--side", "right", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0 and "verdict: ACCEPT" in text and "start: landmarks" in text
    T = np.array(json.loads(out.read_text())["transform"])
    err = tf.apply(T @ G, atlas.landmarks.knee_center[None]) - atlas.landmarks.knee_center
    assert np.linalg.norm(err) < 0.1  # mm: the atlas's own bone, posed, comes back exactly
    # the same file labelled left: its geometry contradicts it -> exit 2, before any ICP
    d = json.loads((tmp_path / "lm.json").read_text())
    d["side"] = "left"
    (tmp_path / "l2.json").write_text(json.dumps(d))
    assert main(["register", str(tmp_path / "p.csv"), "--landmarks",
                 str(tmp_path / "l2.json")]) == 2
    assert "geometry is a right femur" in capsys.readouterr().err
    assert main(["register", str(tmp_path / "p.csv"), "--landmarks", str(tmp_path / "lm.json"),
                 "--side", "left"]) == 2
    assert "--side is left" in capsys.readouterr().err


def test_register_with_init_file(atlas_surface, distal_faces, tmp_path, capsys):
    P, path = _points(atlas_surface, distal_faces, tmp_path, shift=(0, 0, 0))
    init = tf.perturbation(np.random.default_rng(2), P.mean(0), 10, 5)
    (tmp_path / "init.json").write_text(json.dumps(init.tolist()))
    rc = main(["register", str(path), "--init", str(tmp_path / "init.json")])
    text = capsys.readouterr().out
    assert rc == 0 and "affine" in text and "verdict: ACCEPT" in text


def test_user_errors_exit_2_without_traceback(tmp_path):
    (tmp_path / "bad.json").write_text('{"transform": [[1, 0], [0, 1]]}')
    (tmp_path / "p.csv").write_text("1,2,3\n4,5,6\n7,8,10\n3,1,4\n")
    for args in (["register", str(tmp_path / "missing.csv")],
                 ["register", str(tmp_path / "p.csv"), "--init", str(tmp_path / "bad.json")],
                 ["register", str(tmp_path / "p.csv"), "--atlas", str(tmp_path / "no.stl")],
                 ["register", str(tmp_path / "p.csv"), "--out", str(tmp_path / "no" / "r.json")],
                 ["register", str(tmp_path / "p.csv"), "--out", str(tmp_path)]):
        proc = subprocess.run([sys.executable, "-m", "kneenav", *args], capture_output=True,
                              text=True)
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.startswith("error: ") and "Traceback" not in proc.stderr


def test_no_command_prints_help(capsys):
    assert main([]) == 2
    assert "register" in capsys.readouterr().out


def test_demo_runs_end_to_end(capsys):
    assert main(["demo", "--points", "300", "--seed", "3"]) == 0
    text = capsys.readouterr().out
    assert "rigid" in text and "affine" in text and "Knee centre ML" in text
    rms = [float(line.split()[1]) for line in text.splitlines()
           if line.split()[:1] in (["rigid"], ["affine"]) and "RMS" not in line
           and line.split()[1][0].isdigit()]
    assert len(rms) == 2 and rms[1] <= rms[0] and rms[1] < 1.5  # MRI staircase vs CT atlas


def test_register_rejects_a_partial_digitization_without_labels(tmp_path, capsys):
    """Review finding: a points file has no regions, so the layout check never ran and a
    digitization of the anterior and lateral regions only was ACCEPTED with a 10 mm AP error.
    The regions are now inferred from where the registration puts each point."""
    import kneenav
    from kneenav.anatomy.files import write_landmarks
    from kneenav.anatomy.regions import digitization_points

    atlas = kneenav.load_default_atlas()
    G = tf.perturbation(np.random.default_rng(4), np.zeros(3), 30.0, 50.0)  # atlas -> tracker
    write_landmarks(atlas.landmarks.transformed(G), tmp_path / "lm.json")
    rng = np.random.default_rng(6)
    for regions, want in ((("anterior", "lateral"), 1), (None, 0)):
        kw = {} if regions is None else {"regions": regions}
        P = digitization_points(atlas.surface, atlas.landmarks, n=400, noise_mm=0.3, rng=rng,
                                **kw)
        write_points(tmp_path / "p.csv", tf.apply(G, P))
        rc = main(["register", str(tmp_path / "p.csv"), "--landmarks", str(tmp_path / "lm.json")])
        text = capsys.readouterr().out
        assert rc == want, text
        assert ("missing regions" in text) == (want == 1), text


def test_register_mistakes_name_the_flag_or_the_fix(tmp_path, capsys):
    """Regressions (review 3): the messages say which flag, or that a mesh is not points."""
    from kneenav.cli import main

    p = tmp_path / "p.csv"
    p.write_text("1,2,3\n4,5,6\n7,8,10\n3,1,4\n")
    T = np.eye(4)
    T[:3, 3] = [5, 6, 7]
    np.savetxt(tmp_path / "T_transposed.txt", T.T)
    mesh = tmp_path / "femur.ply"
    mesh.write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    for args, said in ((["register", str(p), "--trim", "1.5"], "--trim"),
                       (["register", str(p), "--max-distance", "-1"], "--max-distance"),
                       (["register", str(mesh)], "is a mesh file"),
                       (["register", str(p), "--init", str(tmp_path / "T_transposed.txt")],
                        "transposed")):
        assert main(args) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error:") and said in err[0], err
