"""benchmarks/ablation.py without training: the pooled figures per cell, Newcombe's interval of the
full - no-latents difference, the ordering check, the table, the job plan and the report written
from a pretended WORK, against hand-computed (or published) values."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks import _ablation_report as rep
from benchmarks import ablation


def test_newcombe_interval_matches_the_published_examples():
    # Newcombe (1998), Stat. Med. 17:873, Table II, method 10: 56/70 - 48/80 and 9/10 - 3/10
    lo, hi = rep.newcombe_interval(56, 70, 48, 80)
    assert (round(lo, 4), round(hi, 4)) == (0.0524, 0.3339)
    lo, hi = rep.newcombe_interval(9, 10, 3, 10)
    assert (round(lo, 4), round(hi, 4)) == (0.1705, 0.8090)


def _run(seed: int, k: int, n: int = 50, errors=(), seconds: float = 100.0) -> dict:
    return {"seed": seed, "successes": k, "episodes": n, "train_seconds": seconds, "steps": 4000,
            "heldout_errors": list(errors)}  # fmt: skip


def test_a_cell_pools_seeds_for_the_interval_and_the_held_out_errors():
    errors = [[0, 0, 1.0], [0, 1, 3.0], [1, 0, 2.0]], [[1, 1, 4.0]], [[1, 1, 6.0]]
    runs = [_run(2, 30, errors=errors[2]), _run(0, 20, errors=errors[0], seconds=90), _run(1, 25, errors=errors[1])]
    c = rep.aggregate_cell(10, "full", runs)
    assert c["seeds"] == [0, 1, 2] and c["successes"] == [20, 25, 30]
    assert c["success_mean"] == pytest.approx(0.5)
    assert (c["pooled_successes"], c["pooled_episodes"]) == (75, 150)
    # Wilson of 75/150: centre 0.5, half-width 1.96 sqrt(0.25/150 + 1.96^2/(4 150^2)) / (1 + 1.96^2/150) = 0.0790
    assert c["success_wilson_95"] == pytest.approx([0.4210, 0.5790], abs=1e-4)
    h = c["heldout"]
    # all: 1 2 3 4 6 -> median 3, p90 4 + 0.6 (6 - 4); index 1: 2 4 6 -> 4, 4 + 0.8 2; right arm there: 4 6 -> 5, 4 + 0.9 2
    assert (h["samples"], h["median_cm"], h["p90_cm"]) == (5, 3.0, pytest.approx(5.2))
    assert (h["idx1_median_cm"], h["idx1_p90_cm"]) == (4.0, pytest.approx(5.6))
    assert (h["idx1_right_median_cm"], h["idx1_right_p90_cm"]) == (5.0, pytest.approx(5.8))
    assert c["train_seconds_mean"] == pytest.approx(290 / 3)


def test_the_mean_over_seeds_differs_from_the_pooled_rate_when_episode_counts_differ():
    c = rep.aggregate_cell(10, "full", [_run(0, 1, n=2), _run(1, 0, n=8)])
    assert c["success_mean"] == pytest.approx(0.25)  # (1/2 + 0/8) / 2
    assert c["pooled_successes"] / c["pooled_episodes"] == pytest.approx(0.1)
    assert c["heldout"]["median_cm"] is None


def _cells(demos: int, counts: dict[str, int]) -> list[dict]:
    return [rep.aggregate_cell(demos, v, [_run(0, k)]) for v, k in counts.items()]


def test_ordering_holds_with_ties_and_reports_the_gap_against_the_goal():
    cells = _cells(10, {"no-latents": 24, "full": 30, "no-rgb": 27, "no-pointmap": 27})
    check = rep.ordering(cells, 10)
    assert check["variants"] == ["full", "no-rgb", "no-pointmap", "no-latents"]
    assert check["holds"] and check["violations"] == []
    gap = check["full_minus_no_latents"]
    assert gap["difference"] == pytest.approx(0.12) and gap["goal_met"]
    assert gap["newcombe_95"] == pytest.approx(list(rep.newcombe_interval(30, 50, 24, 50)))
    assert gap["newcombe_95"][0] < 0 and not gap["interval_above_zero"]  # 12 points on 50 episodes: not resolved
    assert "holds" in rep.ordering_lines(check)[0]
    assert "+12 points" in rep.ordering_lines(check)[1] and rep.ordering_lines(check)[1].endswith("met")


def test_ordering_names_each_violation_and_a_missed_goal():
    cells = _cells(10, {"no-latents": 26, "full": 30, "no-rgb": 20, "no-pointmap": 22}) + _cells(25, {"full": 1})
    check = rep.ordering(cells, 10)
    assert not check["holds"] and check["violations"] == ["no-rgb < no-pointmap", "no-pointmap < no-latents"]
    assert check["full_minus_no_latents"]["difference"] == pytest.approx(0.08)
    assert not check["full_minus_no_latents"]["goal_met"]
    assert "does NOT hold (no-rgb < no-pointmap, no-pointmap < no-latents)" in rep.ordering_lines(check)[0]
    alone = rep.ordering(cells, 25)  # one variant: nothing to order, no gap
    assert not alone["holds"] and alone["full_minus_no_latents"] is None
    assert rep.ordering_lines(alone) == []  # no verdict on nothing to order
    assert rep.goal_demos([10, 25]) == 10 and rep.goal_demos([5, 25]) == 5


def test_the_table_has_one_row_per_cell_in_the_paper_order():
    e = [[1, 1, 4.0], [1, 0, 2.0], [0, 0, 1.0], [0, 1, 3.0], [1, 1, 6.0]]
    cells = [
        rep.aggregate_cell(10, "no-latents", [_run(0, 10)]),
        rep.aggregate_cell(10, "full", [_run(0, 20, errors=e), _run(1, 25), _run(2, 30)]),
    ]
    lines = rep.table_lines(cells)
    assert len(lines) == 3 and lines[1].split()[1] == "full" and lines[2].split()[1] == "no-latents"
    cols = lines[1].split()
    assert cols[:5] == ["10", "full", "3", "50%", "42-58%"]
    assert cols[5:8] == ["20/50", "25/50", "30/50"]
    assert cols[8:12] == ["3.00/5.20", "4.00/5.60", "5.00/5.80", "100"]
    assert lines[2].split()[5:] == ["10/50", "-", "-", "-", "100"]  # no held-out errors


def _settings(tmp_path: Path, **kw) -> ablation.Settings:
    base = dict(work=tmp_path, video_demos=20, labelled=(10,), seeds=2, variants=("no-latents", "full"), episodes=4,
                heldout=2, policy_steps=10, pretrain_steps=10, size=(64, 64), max_steps=50, threads=1)  # fmt: skip
    return ablation.Settings(**{**base, **kw})


def test_the_plan_runs_the_pretraining_chain_first_and_no_latents_beside_it(tmp_path):
    s = _settings(tmp_path)
    tasks = ablation.plan(s)
    names = [t.name for t in tasks]
    assert names[:6] == ["record", "record-videos", "heldout", "subset-10", "vae", "pretrain-full"]
    assert sorted(names[6:]) == sorted(f"policy-10-{v}-s{k}" for v in ("no-latents", "full") for k in (0, 1))
    by = {t.name: t for t in tasks}
    # 20 video demos in two halves of 10 (seeds 0-9 hold the labelled ones, 10-19), held-out from 200000
    assert [(by[n].seed, by[n].demos) for n in ("record", "record-videos", "heldout")] == [
        (0, 10),
        (10, 10),
        (200000, 2),
    ]
    assert by["vae"].deps == ("record", "record-videos")
    assert ablation.pretrain_data(s) == [tmp_path / "data", tmp_path / "videos" / "data"]
    assert ablation.video_parts(_settings(tmp_path, labelled=(15,))) == [("record", 0, 15), ("record-videos", 15, 5)]
    assert ablation.video_parts(_settings(tmp_path, video_demos=10, labelled=(10,))) == [("record", 0, 10)]
    assert [t.name for t in ablation.runnable(tasks, set())] == ["record", "record-videos", "heldout"]
    after = {"record", "record-videos", "heldout", "subset-10"}
    ready = [t.name for t in ablation.runnable([t for t in tasks if t.name not in after], after)]
    assert ready == ["vae", "policy-10-no-latents-s0", "policy-10-no-latents-s1"]  # not the full ones yet
    assert by["policy-10-full-s1"].deps == ("subset-10", "heldout", "pretrain-full")
    assert [t.name for t in ablation.blocked(tasks, {"vae"})] == ["pretrain-full"]
    assert "vae" not in [t.name for t in ablation.plan(_settings(tmp_path, variants=("no-latents",)))]
    assert ablation.estimate_total_s(600.0, [300.0, 300.0, 300.0], 2) == 1050.0


def test_each_variant_pretrains_its_branches_and_windows_over_the_shared_vaes(tmp_path):
    s = _settings(
        tmp_path,
        variants=(
            "full", "no-rgb", "no-pointmap", "full-stride1", "full-keypose", "full-pastdrop", "full-nopast", "full-hidecur"
        ),
    )  # fmt: skip
    cfgs = {v: ablation.latents_config(s, v) for v in s.variants}
    assert {v: tuple(c.model.branches) for v, c in cfgs.items()} == {
        "full": ("pointmap", "rgb"), "no-rgb": ("pointmap",), "no-pointmap": ("rgb",),
        "full-stride1": ("pointmap", "rgb"), "full-keypose": ("pointmap", "rgb"),
        "full-pastdrop": ("pointmap", "rgb"), "full-nopast": ("pointmap", "rgb"),
        "full-hidecur": ("pointmap", "rgb")}  # fmt: skip
    windows = {v: (c.options.stride, c.options.future) for v, c in cfgs.items()}
    assert windows["full"] == windows["no-rgb"] == (4, "stride")  # the tiny preset's
    assert (windows["full-stride1"], windows["full-keypose"]) == ((1, "stride"), (4, "keypose"))
    dropouts = {v: c.model.diffusion.past_dropout for v, c in cfgs.items()}
    assert dropouts == {**{v: 0.0 for v in cfgs}, "full-pastdrop": 0.5, "full-nopast": 1.0}
    assert [v for v, c in cfgs.items() if c.model.diffusion.hide_current] == ["full-hidecur"]
    assert {c.options.vae_run for c in cfgs.values()} == {str(tmp_path / "pretrain-vae")}
    by = {t.name: t for t in ablation.plan(s)}
    assert {"pretrain-full-stride1", "pretrain-full-keypose", "policy-10-full-keypose-s1"} <= set(by)
    # the first latent run encodes the frames, the others wait for it and link its cache
    assert by["pretrain-full"].deps == ("vae",) and by["pretrain-full-keypose"].deps == ("vae", "pretrain-full")
    steps = ablation.latents_config(_settings(tmp_path, latent_steps=2000), "full").train
    assert (steps.steps, cfgs["full"].train.steps) == (2000, 10)  # --latent-steps, else --pretrain-steps


def test_a_latent_run_links_the_cache_of_a_finished_run_with_its_branches(tmp_path):
    s = _settings(tmp_path)
    assert ablation.link_latent_cache(s, tmp_path / "pretrain-full", ("pointmap", "rgb")) is None  # none yet
    rgb_only = tmp_path / "pretrain-rgb" / "latent_cache"
    rgb_only.mkdir(parents=True)
    (rgb_only / "rgb.npy").write_bytes(b"r")
    (rgb_only / "index.json").write_text(json.dumps({"frames": 7, "branches": ["rgb"]}))
    assert ablation.link_latent_cache(s, tmp_path / "pretrain-full", ("pointmap", "rgb")) is None  # lacks pointmap
    src = ablation.link_latent_cache(s, tmp_path / "pretrain-full-keypose", ("rgb",))
    linked = tmp_path / "pretrain-full-keypose" / "latent_cache"
    assert src == tmp_path / "pretrain-rgb" and (linked / "rgb.npy").read_bytes() == b"r"
    assert (linked / "rgb.npy").stat().st_ino == (rgb_only / "rgb.npy").stat().st_ino  # a link, not a copy
    assert json.loads((linked / "index.json").read_text())["frames"] == 7
    assert ablation.link_latent_cache(s, tmp_path / "pretrain-full-keypose", ("rgb",)) is None  # has one already


def _pretend_policy(s: ablation.Settings, demos: int, variant: str, seed: int, k: int) -> None:
    out = ablation.policy_dir(s, demos, variant, seed)
    out.mkdir(parents=True)
    (out / ablation.ROLLOUT_JSON).write_text(json.dumps({"successes": k, "episodes": s.episodes}))
    (out / ablation.TRAINING_JSON).write_text(json.dumps({"seconds": 50.0, "steps": 10}))
    (out / ablation.HELDOUT_JSON).write_text(json.dumps({"errors": [[1, 1, 2.0]]}))


def test_the_report_reads_work_and_writes_the_json_and_the_bars(tmp_path, capsys):
    s = _settings(tmp_path)
    for seed, (k_full, k_lang) in enumerate([(4, 1), (3, 1)]):
        _pretend_policy(s, 10, "full", seed, k_full)
        _pretend_policy(s, 10, "no-latents", seed, k_lang)
    tasks = ablation.plan(s)
    assert [t.name for t in tasks if ablation.is_done(t, s)] == [t.name for t in tasks if t.kind == "policy"]
    figures = ablation.report(s, tmp_path / "a.json", tmp_path / "a.png", wall_s=1.0)
    saved = json.loads((tmp_path / "a.json").read_text())
    assert saved["goal"]["demos"] == 10
    assert saved["goal"]["difference"] == pytest.approx(7 / 8 - 2 / 8)
    assert saved["ordering"]["10"]["holds"] and saved["setup"]["rollout_seeds"] == [100000, 100003]
    assert [(c["variant"], c["successes"]) for c in saved["cells"]] == [("no-latents", [1, 1]), ("full", [4, 3])]
    assert (tmp_path / "a.png").stat().st_size > 1000 and figures["plot"] == str(tmp_path / "a.png")
    out = capsys.readouterr().out
    assert "10 demos: ordering full 88% >= no-latents 25%: holds" in out


@pytest.mark.parametrize(
    "flags",
    [
        ["--labelled", "10,300"],
        ["--variants", "full,w/o-rgb"],
        ["--seeds", "0"],
        ["--labelled", "ten"],
        ["--latent-steps", "0"],
    ],
)
def test_bad_flags_are_usage_mistakes(flags):
    with pytest.raises(SystemExit) as exc:
        ablation.parse_args(flags)
    assert exc.value.code == 2


@pytest.mark.slow(minutes=3)
@pytest.mark.sim
def test_the_whole_chain_at_toy_sizes(tmp_path):
    """The script end to end (4 video demos, 2 labelled, 20 policy steps, 2 rollouts; a few minutes on
    one core): it exits 0 and its JSON holds every variant's cell with rollouts and held-out errors."""
    argv = ["--work", str(tmp_path), "--video-demos", "4", "--labelled", "2", "--seeds", "1", "--episodes", "2",
            "--heldout", "2", "--policy-steps", "20", "--pretrain-steps", "10", "--latent-steps", "10", "--jobs", "1", "--max-steps", "60"]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    done = subprocess.run(
        [sys.executable, str(Path(ablation.__file__)), *argv], env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    figures = json.loads((tmp_path / "ablation.json").read_text())
    assert sorted(c["variant"] for c in figures["cells"]) == sorted(rep.VARIANTS)
    assert all(c["episodes"] == [2] and c["heldout"]["samples"] > 0 for c in figures["cells"])
    assert "2 demos: ordering" in done.stdout and (tmp_path / "ablation.png").is_file()
