import json

from rishw.cli import main


def test_demo_writes_its_folder(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert str(out.resolve()) in printed.splitlines()[-1], "the folder is named at the end"
    for name in ("feed.png", "tables.png", "pattern_cuts.png", "pattern_cuts.csv", "table_0deg.json", "table_10deg.json"):
        assert (out / name).stat().st_size > 0, name
    assert json.loads((out / "table_10deg.json").read_text())["az_deg"] == 10.0
    for move in ("track_0_10", "track_0_30"):
        assert (out / move / "compare.png").exists()
        for plan in ("direct", "row-by-row", "flip-budget"):
            assert json.loads((out / move / plan / "summary.json").read_text())["plan"] == plan
