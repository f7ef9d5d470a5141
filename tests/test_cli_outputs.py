"""The PNGs of demo, profile and fig1 go to the folder given by --out (created when missing;
default the current folder)."""
import json

from rti_qih import cli

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_demo_and_profile_write_their_pngs_into_out(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["demo", "--duration", "0.4", "--out", "plots", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["plot"] == "plots/rti_qih_demo.png"
    assert cli.main(["profile", "--duration", "0.4", "--x0", "0,0,0.3,0", "--out", "plots", "--json"]) == 0
    plots = json.loads(capsys.readouterr().out)["plots"]
    assert plots == {"histogram": "plots/rti_qih_latency_hist.png", "timeseries": "plots/rti_qih_latency_timeseries.png"}
    for name in ("rti_qih_demo.png", "rti_qih_latency_hist.png", "rti_qih_latency_timeseries.png"):
        assert (tmp_path / "plots" / name).read_bytes()[:8] == PNG_MAGIC
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plots"]  # nothing in the current folder


def test_fig1_out_folder_and_missing_parent(tmp_path, capsys):
    assert cli.main(["fig1", "--solver", "rti", "--out", str(tmp_path / "figs"), "--json"]) == 0
    paths = json.loads(capsys.readouterr().out)["plots"]
    assert paths and all(p.startswith(str(tmp_path / "figs")) for p in paths)
    assert cli.main(["demo", "--duration", "0.4", "--out", str(tmp_path / "no" / "such")]) == 2
    assert "--out: directory" in capsys.readouterr().err
