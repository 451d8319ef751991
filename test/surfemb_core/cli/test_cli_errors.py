"""The dispatcher: bad input and I/O failures print one line and exit 1; DEBUG keeps the
traceback."""

from __future__ import annotations

from pathlib import Path

from surfemb_core.cli import error_line, main

ASSETS = Path(__file__).resolve().parents[3] / "surfemb_core" / "assets" / "objects"


def _lines(err: str) -> list[str]:
    return [ln for ln in err.strip().splitlines() if ln.strip()]


def test_synth_preview_of_no_image(tmp_path, capsys):
    rc = main(["synth", "--models", str(ASSETS), "--out", str(tmp_path / "ds"), "--images", "0",
               "--preview", str(tmp_path / "p.png")])
    lines = _lines(capsys.readouterr().err)
    assert rc == 1 and len(lines) == 1
    assert lines[0] == "surfemb synth: error: --preview needs at least one image (--images 0)"
    assert not (tmp_path / "ds").exists()


def test_show_results_out_under_a_file(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    rc = main(["show-results", "--results", str(tmp_path / "afile"), "--dataset",
               str(tmp_path / "none"), "--out", str(tmp_path / "afile" / "x.png")])
    lines = _lines(capsys.readouterr().err)
    assert rc == 1 and len(lines) == 1 and lines[0].startswith("surfemb show-results: error: ")


def test_error_line_names_the_path():
    err = NotADirectoryError(20, "Not a directory", "out/afile/sub")
    assert error_line(err) == "Not a directory: out/afile/sub"
    err = PermissionError(13, "Permission denied", "/root/x.csv")
    assert error_line(err) == "Permission denied: /root/x.csv"
    assert error_line(ValueError("two\n  lines")) == "two lines"
