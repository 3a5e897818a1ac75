"""The README's demo: simulate the Maltese block, refine both ways, compare with the truth."""

from colmap_rig.cli import main


def test_demo_runs_and_constrained_beats_unconstrained_in_object_space(tmp_path, capsys):
    assert main(["-q", "demo", str(tmp_path / "demo")]) == 0
    text = capsys.readouterr().out
    assert "== constrained" in text and "== unconstrained" in text and "Δrot vs truth" in text
    lines = [line.split() for line in text.splitlines() if line.strip().startswith(("constrained", "unconstrained"))
             and "points" in line]
    rms = {words[0]: (float(words[2]), float(words[7])) for words in lines}   # points, centres [m]
    assert rms["constrained"][0] < rms["unconstrained"][0] and rms["constrained"][1] < rms["unconstrained"][1]
    for mode in ("constrained", "unconstrained"):
        assert (tmp_path / "demo" / mode / "report.html").is_file()
