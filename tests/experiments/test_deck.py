"""runs/experiments/deck.py: scene overrides, the run plan and the table/IoU bookkeeping,
on a tiny sand column (serial, in-process)."""

from __future__ import annotations

import copy
import importlib.util
import math
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def deck():
    spec = importlib.util.spec_from_file_location("deck", ROOT / "runs/experiments/deck.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["deck"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop("deck", None)


def _tiny_sand() -> dict:
    data = tomllib.loads((ROOT / "runs/sand2d.toml").read_text())
    h = 1.0 / 64
    data["domain"] = {"size": [0.5, 0.25], "dx": h, "wall_cells": 3}
    data["bodies"] = [
        {"shape": "box", "material": "sand", "lower": [0.2, 3 * h], "upper": [0.3, 9 * h]}
    ]
    return data


def test_toml_round_trip(deck):
    data = _tiny_sand()
    data["materials"]["sand"]["energy"] = '/a/b "c".pt'
    data["flag"] = True
    assert tomllib.loads(deck.to_toml(data)) == data


def test_case_scene_overrides(deck):
    base = _tiny_sand()
    before = copy.deepcopy(base)
    d = deck.case_scene(base, integrator="implicit", dt=1e-3, end=0.5, interval=0.1,
                        energy={"sand": "elastic"})  # fmt: skip
    assert d["integrator"]["type"] == "implicit" and d["integrator"]["dt"] == 1e-3
    assert d["time"]["end"] == 0.5 and d["output"]["interval"] == 0.1
    assert d["materials"]["sand"]["energy"] == "elastic"
    assert base == before  # the base is not modified


def test_plan(deck):
    entry = deck.DECK["sand2d"]
    runs = deck.plan("sand2d", entry, ("trained", "elastic"), stable_dt=1e-4)
    names = [r["run"] for r in runs]
    assert names == ["explicit_1e-05", "explicit_1e-05_fine", "explicit_cfl",
                     "implicit_trained_1e-05", "implicit_trained_1e-03",
                     "implicit_elastic_1e-05", "implicit_elastic_1e-03"]  # fmt: skip
    by = {r["run"]: r for r in runs}
    assert by["implicit_trained_1e-03"]["energy"]["sand"].endswith("models/sand2d.pt")
    assert by["implicit_elastic_1e-05"]["energy"] == {"sand": "elastic"}
    assert by["implicit_elastic_1e-05"]["end"] == entry.fine_end
    assert by["explicit_cfl"]["dt"] == 1e-4
    stiff = deck.DECK["metal2d_stiff"]  # no ground truth at 1e-5: explicit at its limit is it
    runs = deck.plan("metal2d_stiff", stiff, ("trained", "elastic"), stable_dt=4.26e-7)
    assert [r["run"] for r in runs] == [
        "explicit_4e-07",
        "explicit_4e-07_fine",
        "implicit_trained_1e-03",
        "implicit_trained_1e-02",
        "implicit_elastic_1e-03",
        "implicit_elastic_1e-02",
    ]
    by = {r["run"]: r for r in runs}
    assert by["explicit_4e-07"]["dt"] == 4.26e-7 and by["explicit_4e-07"]["end"] == stiff.end
    assert by["implicit_trained_1e-02"]["energy"]["metal"].endswith("models/metal2d.pt")
    assert (ROOT / stiff.scene).exists() and (ROOT / stiff.models["metal"]).exists()


def test_plan_3d_has_no_short_window(deck):
    """The 3D entries: the explicit run at the CFL limit is the reference, no Δt = 1e-5 runs."""
    for name in ("sand3d", "snow3d", "metal3d"):
        entry = deck.DECK[name]
        runs = deck.plan(name, entry, ("trained", "elastic"), stable_dt=2e-4)
        assert [r["run"] for r in runs] == [
            "explicit_2e-04",
            "implicit_trained_1e-03",
            "implicit_elastic_1e-03",
        ]
        assert {r["window"] for r in runs} == {"large"}
        assert (ROOT / entry.scene).exists()
        assert all((ROOT / m).exists() for m in entry.models.values())


def test_command_line_overrides(deck):
    """--dt replaces the implicit runs' large Δt; --fine-end-time only where a short window is."""
    args = deck._args(["--scene", "sand3d", "--dt", "4e-3", "--end-time", "0.2"])
    entry = deck.with_overrides(deck.DECK["sand3d"], args)
    assert (entry.large_dt, entry.end) == (4e-3, 0.2)
    runs = deck.plan("sand3d", entry, ("elastic",), stable_dt=4.25e-4)
    assert [(r["run"], r["dt"], r["end"]) for r in runs] == [
        ("explicit_4e-04", 4.25e-4, 0.2),
        ("implicit_elastic_4e-03", 4e-3, 0.2),
    ]
    kept = deck.with_overrides(deck.DECK["sand2d"], deck._args(["--fine-end-time", "0.01"]))
    assert (kept.large_dt, kept.end, kept.fine_end) == (1e-3, deck.DECK["sand2d"].end, 0.01)


def test_runs_and_bookkeeping(deck, tmp_path, capfd):
    """Every run of a tiny deck, then the rows: IoU against the window's truth, ratios."""
    base = _tiny_sand()
    entry = deck.Entry("runs/sand2d.toml", {"sand": "models/sand2d.pt"}, end=2e-3,
                       interval=1e-3, fine_end=6e-5, fine_interval=3e-5)  # fmt: skip
    runs = deck.plan("tiny", entry, ("trained", "elastic"), stable_dt=4e-4)
    records = {s["run"]: deck.run_case(s, tmp_path / s["run"], base, ROOT / "runs") for s in runs}
    # the progress lines a crashed run is recovered from parse (recover_crashed)
    stepped = [m for m in deck._FRAME_LINE.finditer(capfd.readouterr().out) if int(m["step"])]
    assert stepped and all(float(m["fp"]) >= 1.0 for m in stepped)
    assert records["implicit_trained_1e-03"]["steps"] == 2
    assert records["explicit_1e-05_fine"]["steps"] == 6
    rows = deck.measure(records, tmp_path, frame=0.02)
    by = {r["run"]: r for r in rows}
    assert by["explicit_1e-05"]["iou_final"] == 1.0
    assert by["explicit_1e-05"]["vs_explicit"] == pytest.approx(1.0)
    for name in ("implicit_trained_1e-05", "implicit_elastic_1e-05"):
        assert len(by[name]["iou"]) == 3  # t = 0, 3e-5, 6e-5 against the fine truth
        assert by[name]["fixed_point_per_step"] >= 1.0
    r = by["implicit_elastic_1e-03"]
    assert len(r["iou"]) == 3 and 0.5 < r["iou_min"] <= 1.0
    truth = records["explicit_1e-05"]
    expected = (truth["wall_s"] / truth["sim_time"]) / (
        records["implicit_elastic_1e-03"]["wall_s"] / records["implicit_elastic_1e-03"]["sim_time"]
    )
    assert r["vs_explicit"] == pytest.approx(expected)
    assert r["s_per_frame"] == pytest.approx(r["wall_s"] / r["t_end"] * 0.02)
    assert math.isnan(by["explicit_cfl"]["fixed_point_per_step"])
    text = deck.table(rows)
    assert text.count("\n") == len(rows) + 1 and "implicit_trained_1e-03" in text
    assert deck.KEPT not in text  # one invocation: every ratio side by side
    # a reference that --reuse kept from another invocation (or from before they were
    # recorded) marks the ratios to it
    kept = copy.deepcopy(records)
    kept["explicit_cfl"]["invocation"] = "another"
    del kept["explicit_1e-05"]["invocation"]
    by_kept = {r["run"]: r for r in deck.measure(kept, tmp_path, frame=0.02)}
    r_kept = by_kept["implicit_elastic_1e-03"]
    assert not r_kept["vs_explicit_cfl_side_by_side"] and not r_kept["vs_explicit_side_by_side"]
    assert by_kept["explicit_cfl"]["vs_explicit_cfl_side_by_side"]  # against itself
    assert by_kept["explicit_1e-05"]["vs_explicit_side_by_side"]  # itself, though unrecorded
    kept_text = deck.table(list(by_kept.values()))
    assert f"{deck._f(r_kept['vs_explicit_cfl'], '.3g')}{deck.KEPT}" in kept_text
    assert "not timed side by side" in kept_text
    deck.plot_iou("tiny", rows, tmp_path / "iou.png")
    large = [(n, tmp_path / n) for n in by if by[n]["window"] == "large"]
    deck.plot_frames("tiny", large, [1e-3, 2e-3], tmp_path / "frames.png", "large", 5e-4)
    assert (tmp_path / "iou.png").stat().st_size > 0 and (tmp_path / "frames.png").exists()


def test_tiny_3d_deck_figures(deck, tmp_path):
    """A tiny 3D deck: one window only, the side-view frames, the IoU plot, the 3D renders."""
    data = tomllib.loads((ROOT / "runs/sand3d.toml").read_text())
    h = 1.0 / 32
    data["domain"] = {"size": [0.375, 0.375, 0.375], "dx": h, "wall_cells": 3}
    data["particles"]["per_cell"] = 1
    data["bodies"] = [
        {
            "shape": "box",
            "material": "sand",
            "lower": [0.15, 0.15, 3 * h],
            "upper": [0.225, 0.225, 6 * h],
        }
    ]
    entry = deck.Entry("runs/sand3d.toml", {"sand": "models/sand3d.pt"}, truth_dt=None,
                       fine_dt=None, end=2e-3, interval=1e-3)  # fmt: skip
    runs = deck.plan("tiny3d", entry, ("elastic",), stable_dt=5e-4)
    records = {s["run"]: deck.run_case(s, tmp_path / s["run"], data, ROOT / "runs") for s in runs}
    rows = deck.measure(records, tmp_path, frame=0.02)
    assert [r["run"] for r in rows] == ["explicit_5e-04", "implicit_elastic_1e-03"]
    assert 0.5 < rows[1]["iou_min"] <= 1.0 and len(rows[1]["iou"]) == 3
    # the reference runs at the CFL limit: the ratio is against it, not against Δt = 1e-5
    assert math.isnan(rows[1]["vs_explicit"]) and rows[0]["vs_explicit_cfl"] == pytest.approx(1)
    assert rows[1]["vs_explicit_cfl"] > 0.0
    deck.plot_iou("tiny3d", rows, tmp_path / "iou.png")
    large = [(r["run"], tmp_path / r["run"]) for r in rows]
    deck.plot_frames("tiny3d", large, [2e-3], tmp_path / "frames.png", "large", 5e-4)
    written = deck.render_3d("tiny3d", large, tmp_path)
    assert written == ["tiny3d_explicit_5e-04.png", "tiny3d_implicit_elastic_1e-03.png"]
    for name in ("iou.png", "frames.png", *written):
        assert (tmp_path / name).stat().st_size > 0


def test_plan_condensed_only_for_von_mises(deck):
    metal = deck.plan("metal3d", deck.DECK["metal3d"], ("elastic", "condensed"), stable_dt=4e-5)
    assert [r["run"] for r in metal][-1] == "implicit_condensed_1e-03"
    assert metal[-1]["energy"] == {"metal": "condensed"}
    sand = deck.plan("sand3d", deck.DECK["sand3d"], ("elastic", "condensed"), stable_dt=4e-4)
    assert "implicit_condensed_1e-03" not in [r["run"] for r in sand]
