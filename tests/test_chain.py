"""The assessment chain end to end on simulated buildings (pipeline.chain, `quaketag assess`)."""

import json

import numpy as np
import pytest

from cli.main import main
from clients.sim import scenario
from clients.sim.groundmotion import stochastic_ground_motion
from pipeline import consensus, drift, uncertainty
from pipeline.chain import assess_folder
from pipeline.config import CONFIG_VERSION, chain_config
from pipeline.displacement import Integration, floor_displacements
from pipeline.floors import still_records
from pipeline.io import read_recording
from pipeline.preprocess import slip_mask_rows
from pipeline.tagging import contested_floors, placard

BUILDING = {
    "building_id": "c3",
    "story_heights_m": [4.0, 3.6, 3.6],
    "structure_type": "steel-moment-frame",
    "first_period_s": 0.7,
}
MIX = [("galaxy-s7", "rubber-shell"), ("lg-g5", "grippy-shell"), ("galaxy-s5", "bare")]


def build(tmp_path, *, skip=(), pga=3.0, seed=5, per_floor=MIX):
    motion = stochastic_ground_motion(seed=seed, duration_s=12.0, pga_m_s2=pga)
    phones = [
        scenario.PhoneSpec(floor=f, model=m, surface=s)
        for f in range(4)
        if f not in skip
        for m, s in per_floor
    ]
    result = scenario.simulate_scenario(motion, BUILDING, phones, seed=seed)
    return scenario.write_scenario(result, tmp_path), result.truth


@pytest.fixture(scope="module")
def full_folder(tmp_path_factory):
    # 1.5 m/s^2 keeps the frame near elastic (its top story just past yield): its
    # residual drift is small
    return build(tmp_path_factory.mktemp("full"), pga=1.5)


@pytest.fixture(scope="module")
def full(full_folder):
    folder, truth = full_folder
    return assess_folder(folder), truth


def test_result_follows_the_contract(full):
    result, _ = full
    assert result["building_id"] == "c3"
    assert result["tag"] in {"green", "yellow", "red", "unknown"}
    assert [s["story"] for s in result["stories"]] == [1, 2, 3]
    assert [f["floor"] for f in result["floors"]] == [0, 1, 2, 3]
    assert result["event"]["start"].endswith("Z") and result["event"]["end"].endswith("Z")
    for story in result["stories"]:
        assert story["source"] == "measured"
        assert story["peak_idr_low"] <= story["peak_idr"] <= story["peak_idr_high"]
    assert all(len(f["devices_used"]) == 3 for f in result["floors"])
    assert result["provenance"]["config"]["version"] == CONFIG_VERSION
    assert result["provenance"]["height_filter"] is None  # step 6a is off by default
    assert result["provenance"]["config"]["slip"]["method"] == "lstm"
    timings = result["provenance"]["timings_s"]
    steps = {"stamps", "denoise", "slip", "orient", "sync", "fuse", "integrate", "drift"}
    assert set(timings) == steps
    assert all(t >= 0 for t in timings.values())


def test_drift_is_close_to_the_truth(full):
    """Three phones a floor, one of them a bare phone that slides: peak IDR within 15 %.

    Measured 0 %, -1 %, -6 % (-10 %, -2 %, -13 % with the high-pass alone, see the
    next test); bench/assess measures the chain over 27 buildings.
    """
    result, truth = full
    est = np.array([s["peak_idr"] for s in result["stories"]])
    true = np.array([s["peak_idr"] for s in truth["stories"]])
    assert np.all(np.abs(est - true) <= 0.15 * true), (est, true)
    assert result["tag"] == truth["tag"]


def test_the_restored_low_band_brings_every_story_closer_to_the_truth(full, full_folder):
    """Step 5b (pipeline/shear.py) against the high-pass alone on the same folder."""
    result, truth = full
    folder, _ = full_folder
    plain = assess_folder(folder, {"drift": {"restore_low_band": False}})
    true = np.array([s["peak_idr"] for s in truth["stories"]])
    restored = np.array([s["peak_idr"] for s in result["stories"]])
    high_passed = np.array([s["peak_idr"] for s in plain["stories"]])
    assert np.all(np.abs(restored - true) < np.abs(high_passed - true))
    provenance = result["provenance"]["low_band_restored"]
    assert [s["story"] for s in provenance] == [1, 2, 3]
    assert all(s["applied"] and s["r2"] > 0.9 for s in provenance)
    assert plain["provenance"]["low_band_restored"] is None


def test_clock_offsets_are_recovered(full):
    result, truth = full
    true = {d["device_id"]: d["clock_offset_s"] for d in truth["devices"]}
    est = {p["device_id"]: p["clock_offset_s"] for p in result["provenance"]["phones"]}
    errors = np.array([est[d] - true[d] for d in true])
    # one common shift is the time base's own error; the relative offsets are what matter
    assert np.max(np.abs(errors - np.median(errors))) < 0.02


def test_step_4b_puts_every_floor_on_the_ground_floors_time_base(full_folder, tmp_path):
    """The modal retiming against the truth: the simulator's clocks, each phone's anti-alias
    delay (a causal Butterworth: its group delay at low frequency, which aligning needs too)
    and 60 ms more on every floor-2 clock, where step 2 alone goes wrong."""
    import shutil

    from scipy import signal

    from clients.sim.sensor import anti_alias_sos, phone_model

    def record_delay_s(model: str) -> float:
        b, a = signal.sos2tf(anti_alias_sos(phone_model(model), 2000.0))
        return float(signal.group_delay((b, a), w=[1.0], fs=2000.0)[1][0]) / 2000.0

    source, truth = full_folder
    folder = shutil.copytree(source, tmp_path / "shifted")
    for csv in folder.glob("c3-f2-*.csv"):
        if not csv.name.endswith(".slip.csv"):
            head, *rows = csv.read_text().splitlines()
            moved = [f"{float(r.split(',', 1)[0]) + 0.06:.6f},{r.split(',', 1)[1]}" for r in rows]
            csv.write_text("\n".join([head, *moved]) + "\n")
    true = {
        d["device_id"]: d["clock_offset_s"]
        + record_delay_s(d["model"])
        + (0.06 if d["floor"] == 2 else 0.0)
        for d in truth["devices"]
    }

    def floor_errors_ms(result):
        used = [p for p in result["provenance"]["phones"] if p["used"]]
        err = [
            np.median([p["clock_offset_s"] - true[p["device_id"]] for p in used if p["floor"] == f])
            for f in range(4)
        ]
        return 1e3 * (np.array(err) - err[0])

    result = assess_folder(folder)
    modal = result["provenance"]["modal_sync"]
    assert modal["applied"] is True and modal["explained"] > 0.95
    assert set(modal["floors"]) == {"0", "1", "2", "3"}
    json.dumps(modal)  # plain JSON types in the provenance
    with_4b = floor_errors_ms(result)
    step_2_alone = floor_errors_ms(assess_folder(folder, {"sync": {"modal": False}}))
    assert np.max(np.abs(with_4b)) < 3.0, with_4b
    assert np.max(np.abs(step_2_alone)) > 6.0, step_2_alone


@pytest.mark.parametrize(
    ("params", "match"),
    [
        ({"modal": 1}, "true or false"),
        ({"modal_min_explained": 0}, "modal_min_explained"),
        ({"modal_min_explained": 1.5}, "modal_min_explained"),
        ({"modal_min_observed_fraction": "0.9"}, "modal_min_observed_fraction"),
        ({"modal_max_sd_s": -0.01}, "modal_max_sd_s"),
    ],
)
def test_step_4b_settings_are_checked(params, match):
    with pytest.raises(ValueError, match=match):
        chain_config({"sync": params})


def test_floor_without_phones_is_interpolated(tmp_path):
    folder, _ = build(tmp_path, skip=(2,))
    result = assess_folder(folder)
    assert [s["source"] for s in result["stories"]] == ["measured", "interpolated", "interpolated"]
    assert result["floors"][2]["devices_used"] == []
    assert result["floors"][2]["peak_displacement_m"] is not None


def test_missing_roof_gives_unknown_stories_never_zero(tmp_path):
    folder, _ = build(tmp_path, skip=(3,), pga=1.0)
    result = assess_folder(folder)
    top = result["stories"][2]
    assert top["source"] == "unknown" and top["peak_idr"] is None
    # the measured stories cannot rule out a higher drift up there: no definite tag unless red
    assert result["tag"] in {"unknown", "red"}


def test_a_broken_phone_is_rejected_not_fatal(tmp_path):
    folder, _ = build(tmp_path, pga=2.0)
    (folder / "c3-f1-p03.csv").write_text("time_s,ax_mps2,ay_mps2,az_mps2\n1.0,nan,0,9.8\n")
    result = assess_folder(folder)
    rejected = [r for f in result["floors"] for r in f["devices_rejected"]]
    assert any(r["device_id"] == "c3-f1-p03" for r in rejected) or any(
        u["stem"] == "c3-f1-p03" for u in result["provenance"]["unreadable"]
    )
    assert result["stories"][0]["peak_idr"] is not None


@pytest.mark.parametrize(("pga", "seed"), [(2.0, 5), (2.0, 3)])
def test_placard_is_never_less_severe_than_the_truth(tmp_path, pga, seed):
    """Yielding frames whose drift the high-pass underestimates: the band still decides."""
    folder, truth = build(tmp_path, pga=pga, seed=seed)
    result = assess_folder(folder)
    order = ["green", "yellow", "red"]
    assert result["tag"] == "unknown" or order.index(result["tag"]) >= order.index(truth["tag"])


def test_the_seeds_mdtw_sync_runs_the_chain_end_to_end(full_folder, full):
    folder, _ = full_folder
    seed_way = assess_folder(folder, {"sync": {"method": "mdtw"}})
    assert seed_way["provenance"]["config"]["sync"]["method"] == "mdtw"
    default, _ = full
    for ours, theirs in zip(default["stories"], seed_way["stories"], strict=True):
        assert theirs["peak_idr"] == pytest.approx(ours["peak_idr"], rel=0.1)


def _as_triggered(folder, out, pre_trigger_s=2.0):
    """A copy of ``folder`` as phones uploading around their trigger would leave it: each
    recording from ``pre_trigger_s`` before the shaking (30 s in), its first 10 s beside it
    as ``<stem>.noise.csv`` (CONTRACT §1, §7)."""
    import shutil

    from pipeline.contract import NOISE_SUFFIX

    shutil.copytree(folder, out)
    for csv in sorted(out.glob("*.csv")):
        head, *rows = csv.read_text().splitlines()
        t = np.array([float(r.split(",", 1)[0]) for r in rows])
        noise = [r for r, ti in zip(rows, t, strict=True) if ti < t.min() + 10.5]
        kept = [r for r, ti in zip(rows, t, strict=True) if ti >= t.min() + 30.0 - pre_trigger_s]
        (out / f"{csv.stem}{NOISE_SUFFIX}").write_text("\n".join([head, *noise]) + "\n")
        csv.write_text("\n".join([head, *kept]) + "\n")
    return out


def test_phones_uploading_from_their_trigger_are_assessed_from_their_noise_windows(
    tmp_path, full_folder, full
):
    folder, _ = full_folder
    streamed, _ = full
    triggered = assess_folder(_as_triggered(folder, tmp_path / "triggered"))
    phones = triggered["provenance"]["phones"]
    assert all(p["used"] and p["stillness_from"].endswith(".noise.csv") for p in phones)
    assert triggered["tag"] == streamed["tag"]
    for ours, theirs in zip(streamed["stories"], triggered["stories"], strict=True):
        assert theirs["peak_idr"] == pytest.approx(ours["peak_idr"], rel=0.02)
    # without their noise windows the same records hold no stillness to measure
    for noise in (tmp_path / "triggered").glob("*.noise.csv"):
        noise.unlink()
    blind = assess_folder(tmp_path / "triggered")  # never the shaking taken for the noise
    assert blind["tag"] == "unknown"
    reasons = [r["reason"] for f in blind["floors"] for r in f["devices_rejected"]]
    assert reasons and all("starts shaking" in r and "no noise window" in r for r in reasons)


def test_a_still_record_keeps_its_own_stillness_beside_a_noise_window(tmp_path, full_folder, full):
    import shutil

    from pipeline.contract import NOISE_SUFFIX

    folder, _ = full_folder
    streamed, _ = full
    copy = tmp_path / "with-noise"
    shutil.copytree(folder, copy)
    for csv in sorted(copy.glob("*.csv")):
        head, *rows = csv.read_text().splitlines()
        (copy / f"{csv.stem}{NOISE_SUFFIX}").write_text("\n".join([head, *rows[:2100]]) + "\n")
    result = assess_folder(copy)
    assert all("stillness_from" not in p for p in result["provenance"]["phones"])
    assert result["stories"] == streamed["stories"]


def test_config_overrides_are_checked():
    assert chain_config({"fuse": {"process_noise_m2_s4": 0.1}}).fuse.process_noise_m2_s4 == 0.1
    with pytest.raises(ValueError, match="unknown chain step"):
        chain_config({"teleport": {}})
    with pytest.raises(ValueError, match="unknown parameters"):
        chain_config({"fuse": {"q": 1}})
    with pytest.raises(ValueError, match="must be an object"):
        chain_config({"fuse": 5})
    with pytest.raises(ValueError, match="object of steps"):
        chain_config([1])
    with pytest.raises(ValueError, match="grid_fs_hz"):
        chain_config({"stamps": {"grid_fs_hz": 0}})


def test_cli_assess_and_slip(tmp_path, capsys):
    folder, _ = build(tmp_path / "b", pga=2.5)
    out = tmp_path / "result.json"
    assert main(["assess", str(folder), "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["building_id"] == "c3"
    assert "c3:" in capsys.readouterr().out
    stem = folder / "c3-f0-p02.csv"  # the bare phone on the ground floor
    mask_path = tmp_path / "mask.csv"
    assert main(["slip", str(stem), "--out", str(mask_path)]) == 0
    rows = mask_path.read_text().splitlines()
    assert rows[0] == "time_s,sliding"
    recording = read_recording(stem)
    assert len(rows) - 1 == recording.n_samples
    labels = np.loadtxt(folder / "truth" / "c3-f0-p02.slip.csv", delimiter=",", skiprows=1)
    mask = np.array([int(r.split(",")[1]) for r in rows[1:]])
    assert np.mean(mask == labels[:, 1]) > 0.95
    np.testing.assert_array_equal(mask, slip_mask_rows(recording))


def test_cli_reports_unwritable_output_and_bad_config(tmp_path, capsys):
    folder, _ = build(tmp_path / "b", pga=1.0)
    bad = tmp_path / "bad.json"
    bad.write_text("[1]")
    assert (
        main(["assess", str(folder), "--out", str(tmp_path / "r.json"), "--config", str(bad)]) == 2
    )
    assert "JSON object" in capsys.readouterr().err
    missing_dir = tmp_path / "nowhere" / "mask.csv"
    assert main(["slip", str(folder / "c3-f0-p00.csv"), "--out", str(missing_dir)]) == 2
    assert "cannot write" in capsys.readouterr().err


def test_cli_assess_reports_a_missing_folder(tmp_path, capsys):
    assert main(["assess", str(tmp_path / "nope"), "--out", str(tmp_path / "r.json")]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert not (tmp_path / "r.json").exists()


def test_a_fake_phone_outvoted_by_its_floor_mates_is_rejected(full_folder, full, tmp_path):
    from bench import sybil

    folder, _ = full_folder
    clean, _ = full
    facts = sybil.scenario_facts(folder)
    fakes = sybil.fakes_for(facts, [2], 1)  # a red-drift sine among floor 2's three phones
    result = assess_folder(sybil.attacked_folder(folder, fakes, tmp_path / "attacked"))
    rejected = {r["device_id"]: r["reason"] for r in result["floors"][2]["devices_rejected"]}
    assert "outvoted by its floor mates" in rejected["c3-f2-sybil00"]
    assert len(result["floors"][2]["devices_used"]) == 3
    # once rejected it takes no part in any step (its clock's pull on the sync included)
    assert (result["tag"], result["stories"]) == (clean["tag"], clean["stories"])


def test_a_placard_resting_on_a_contested_floor_is_not_posted():
    def story(k, peak):
        return {"story": k, "source": "measured", "peak_idr": peak,
                "peak_idr_low": 0.9 * peak, "peak_idr_high": 1.1 * peak}  # fmt: skip

    stories = [story(1, 0.004), story(2, 0.03)]  # story 2 (floors 1-2) makes it red
    assert placard(stories, "steel-moment-frame", None, {}).tag == "red"
    posted = placard(stories, "steel-moment-frame", None, {2: 1})
    assert posted.tag == "unknown" and "floor 2 is contested" in posted.reason
    assert placard(stories, "steel-moment-frame", None, {0: 1}).tag == "red"  # not what drives it
    assert placard([story(1, 0.004)], "steel-moment-frame", None, {1: 3}).tag == "green"

    # floor 1: two phones outvoted on 30 % of the shaking, a camp; floor 2: one on 10 %
    # (under the 20 % share); floor 3: a lone dissenter, not a camp; floor 4: rejected
    # at an earlier step (no share)
    spec = [(1, 0.3), (1, 0.3), (1, 0.0), (2, 0.1), (2, 0.0), (3, 0.6), (3, 0.0), (4, None)]
    tag = chain_config().tag
    shares = contested_floors(
        spec, min_phones=tag.contested_min_phones, fraction=tag.contested_fraction
    )
    assert shares == {1: 2}


def test_a_lone_dissenter_is_rejected_only_while_two_floor_mates_agree():
    limit = chain_config().drift.max_outvoted_fraction  # 0.25
    spec = [(0, 0.26), (0, 0.25), (0, 0), (0, 0), (1, 0.4), (1, 0), (2, 0.5), (2, 0.5), (2, 0)]
    # floor 0: 26 % is over the share, 25 % is not; floor 1 keeps one mate only;
    # floor 2's two dissenters leave one mate: nobody is rejected there either
    floors, shares = zip(*spec, strict=True)
    assert consensus.dissenters(floors, shares, limit) == [0]


def test_a_partly_unknown_building_is_red_only_when_a_known_band_reaches_red():
    unknown = {"story": 3, "source": "unknown", "peak_idr": None}

    def story(k, peak, high):
        return {"story": k, "source": "measured", "peak_idr": peak,
                "peak_idr_low": 0.8 * peak, "peak_idr_high": high}  # fmt: skip

    posted = placard([story(1, 0.02, 0.024), story(2, 0.01, 0.012), unknown],
                     "steel-moment-frame")  # fmt: skip
    assert posted.tag == "unknown" and "do not reach red" in posted.reason
    posted = placard([story(1, 0.022, 0.027), story(2, 0.01, 0.012), unknown],
                     "steel-moment-frame")  # fmt: skip
    assert (posted.tag, posted.max_peak_idr) == ("red", 0.022)


def test_the_model_error_joins_the_bootstrap_band_in_quadrature():
    cfg = chain_config({"drift": {"model_error_fraction": 0.1, "band_level": 0.9}}).drift
    peak = np.array([0.01, 0.02])
    bootstrap = uncertainty.Band(np.array([0.0, -0.003]), np.array([0.0, 0.004]))
    low, high = uncertainty.with_model_error(bootstrap, peak, cfg)
    z = 1.6448536269514722  # the normal's 95th percentile: a two-sided 90 % band
    np.testing.assert_allclose(high, [z * 0.001, np.hypot(0.004, z * 0.002)])
    np.testing.assert_allclose(low, [-z * 0.001, -np.hypot(0.003, z * 0.002)])
    off = chain_config({"drift": {"model_error_fraction": 0.0}}).drift
    band = uncertainty.Band(np.array([-0.001]), np.array([0.002]))
    assert uncertainty.with_model_error(band, np.array([0.01]), off) is band


def test_restored_stories_carry_step_5b_error_once_past_the_yellow_limit():
    """bench/restore_error.py's quantiles, q05 and q95: the truth lies within
    peak / (1 + q), so the edges reach out by peak (1 / (1 + q05) - 1) and
    peak (1 - 1 / (1 + q95)), in quadrature with the band, on restored stories only."""
    cfg = chain_config({"drift": {"restore_error_quantiles": [-0.375, 0.075]}}).drift
    peak = np.array([0.012, 0.004])
    band = uncertainty.Band(np.array([-0.002, -0.001]), np.array([0.003, 0.001]))
    restored = np.array([True, False])
    low, high = uncertainty.with_restoration_error(band, peak, restored, 0.007, cfg)
    up, down = 0.012 * (1 / 0.625 - 1), 0.012 * (1 - 1 / 1.075)
    np.testing.assert_allclose(high, [np.hypot(0.003, up), 0.001])
    np.testing.assert_allclose(low, [-np.hypot(0.002, down), -0.001])
    # a building whose every story stays under the yellow limit keeps its band
    assert uncertainty.with_restoration_error(band, peak / 2, restored, 0.007, cfg) is band
    assert uncertainty.with_restoration_error(band, peak, None, 0.007, cfg) is band


@pytest.mark.parametrize("quantiles", [[0.1, 0.2], [-1.0, 0.1], [-0.3], "wide", [-0.3, True]])
def test_restore_error_quantiles_are_checked(quantiles):
    with pytest.raises(ValueError, match="restore_error_quantiles"):
        chain_config({"drift": {"restore_error_quantiles": quantiles}})


def test_the_softer_corner_widens_the_band_only_beyond_what_noise_gives():
    from pipeline.integrate import ShakingWindow

    fs, heights, corner = 200.0, np.array([3.5, 3.5, 3.5]), 0.25
    cfg = chain_config({"drift": {"restore_low_band": False}})
    t = np.arange(round(70 * fs)) / fs
    rng = np.random.default_rng(11)
    noise = rng.normal(0.0, 0.03, size=(t.size, 4))  # fused floors, still and shaking alike
    window = ShakingWindow(round(12 * fs), t.size, fs)
    measured = np.ones(4, dtype=bool)

    def widened(floor_acc):
        plan = Integration(fs, window, heights, corner, cfg.drift, still_records(floor_acc, window))
        filled, _ = floor_displacements(floor_acc, measured, plan)
        peak = drift.peak_abs(drift.story_drift_ratios(filled.disp_m, heights))
        zero = uncertainty.Band(np.zeros(3), np.zeros(3))
        return uncertainty.widen_for_corner(zero, peak, [floor_acc], measured, [plan], cfg).high

    # noise alone: the softer corner's rise is the noise's, and the band stays put
    np.testing.assert_array_equal(widened(noise), 0.0)
    # floor 2 creeps 5 cm in 4 s (a yielded story's one-sided excursion, mostly under
    # the corner): stories 2 and 3 are widened, by 7 mm over their height or more
    creep = np.clip((t - 30.0) / 4.0, 0.0, 1.0)
    x2 = 0.05 * (3 * creep**2 - 2 * creep**3)  # smooth step
    acc = noise.copy()
    acc[:, 2] += np.gradient(np.gradient(x2, 1 / fs), 1 / fs)
    high = widened(acc)
    assert high[0] == 0.0 and np.all(high[1:] > 0.007 / 3.5)


def test_the_noise_lift_of_a_peak_is_taken_off_the_estimate():
    from pipeline.integrate import ShakingWindow

    fs, heights, corner = 200.0, np.array([3.5]), 0.25
    cfg = chain_config({"drift": {"restore_low_band": False}})
    t = np.arange(round(60 * fs)) / fs
    window = ShakingWindow(round(12 * fs), t.size, fs)
    measured = np.ones(2, dtype=bool)
    envelope = np.where((t >= 20) & (t <= 40), np.sin(np.pi * (t - 20) / 20) ** 2, 0.0)
    roof = 0.002 * envelope * np.sin(2 * np.pi * t)  # 2 mm at 1 Hz: a few noise sds
    signal = np.zeros((t.size, 2))
    signal[:, 1] = np.gradient(np.gradient(roof, 1 / fs), 1 / fs)

    def peak_and_bias(acc):
        plan = Integration(fs, window, heights, corner, cfg.drift, still_records(acc, window))
        filled, _ = floor_displacements(acc, measured, plan)
        idr = drift.story_drift_ratios(filled.disp_m, heights)
        bias = uncertainty.noise_peak_bias([idr], measured, [plan])
        return drift.peak_abs(idr)[0], bias[0]

    truth, no_bias = peak_and_bias(signal)  # no noise in the stillness: no lift
    assert no_bias == 0.0
    raw, corrected = [], []
    for seed in range(16):  # noise of its own, not the draws'
        noisy = signal + np.random.default_rng(100 + seed).normal(0.0, 0.03, signal.shape)
        peak, bias = peak_and_bias(noisy)
        raw.append(peak - truth)
        corrected.append(peak - bias - truth)
    assert np.mean(raw) > 0.15 * truth  # the noise lifts the peak (26 % here)
    assert abs(np.mean(corrected)) < 0.5 * np.mean(raw)  # 9 % left
    off = chain_config({"drift": {"restore_low_band": False, "noise_bias_correction": False}})
    off_plan = Integration(fs, window, heights, corner, off.drift, still_records(noisy, window))
    filled, _ = floor_displacements(noisy, measured, off_plan)
    idr = drift.story_drift_ratios(filled.disp_m, heights)
    assert uncertainty.noise_peak_bias([idr], measured, [off_plan])[0] == 0.0


def test_phones_all_turned_by_one_unknown_angle_give_the_same_drifts(tmp_path, full_folder, full):
    """Rotation invariance of peak_idr: every phone of the building turned by 127 deg in
    its own plane (and told nobody) is assessed as the phones lying along the axes.
    Measured: +0.6, +0.9, +0.1 % (the denoising and slip detection work per axis)."""
    import shutil

    folder, _ = full_folder
    streamed, _ = full
    turned = tmp_path / "turned"
    shutil.copytree(folder, turned, ignore=shutil.ignore_patterns("truth"))
    c, s = np.cos(np.radians(127.0)), np.sin(np.radians(127.0))
    for csv in sorted(turned.glob("*.csv")):
        data = np.loadtxt(csv, delimiter=",", skiprows=1)
        x, y = data[:, 1].copy(), data[:, 2].copy()
        data[:, 1], data[:, 2] = c * x - s * y, s * x + c * y
        header = csv.read_text().splitlines()[0]
        np.savetxt(csv, data, delimiter=",", header=header, comments="", fmt="%.6f")
    result = assess_folder(turned)
    assert result["tag"] == streamed["tag"]
    for ours, theirs in zip(streamed["stories"], result["stories"], strict=True):
        assert theirs["peak_idr"] == pytest.approx(ours["peak_idr"], rel=0.02)
    # the frame is the reference phone's, so the headings are the unturned ones' (measured:
    # within 0.3 deg), whatever the error of those (up to 5 deg here against the truth, 0)
    for ours, theirs in zip(
        streamed["provenance"]["phones"], result["provenance"]["phones"], strict=True
    ):
        apart = (theirs["heading_deg"] - ours["heading_deg"] + 180.0) % 360.0 - 180.0
        assert abs(apart) < 1.0
    truth_apart = [min(p["heading_deg"], 360.0 - p["heading_deg"])
                   for p in streamed["provenance"]["phones"]]  # fmt: skip
    assert max(truth_apart) < 8.0  # the phones lie along the axes: the truth is 0
