"""Reward classifier: labeled frames from the real cell, threshold choice, the false-positive
challenge set (admits a good classifier, rejects a weak one), admission in a block,
reward versions and the ambiguity events."""

from dataclasses import replace

import numpy as np
import pytest

from hil.config import load_config
from hil.rewards.challenge import AdmissionError, admission, build_challenge_set, run_challenge, write_verdict
from hil.rewards.classifier import TrainConfig, choose_threshold, save_classifier, train_classifier
from hil.rewards.frames import CATEGORIES, collect_frames, collect_training_frames

# One worker runs this file under `pytest -n` (`--dist loadgroup`): the trained classifiers are
# built once, not once per worker.
pytestmark = pytest.mark.xdist_group("classifiers")


def test_choose_threshold_meets_the_target_false_positive_rate():
    rng = np.random.default_rng(0)
    for target in (0.0, 0.01, 0.05, 0.2):
        neg = rng.uniform(size=1000)
        thr = choose_threshold(neg, target)
        assert (neg >= thr).mean() <= target
        assert (neg >= thr - 1e-3).mean() > target - 0.01  # and not needlessly high


@pytest.fixture(scope="session")  # session, not module: a worker interleaves other files between these tests
def classifiers(tmp_path_factory):
    """A good and a weak classifier trained on real cell frames, and their challenge verdicts."""
    tmp = tmp_path_factory.mktemp("rewards")
    cfg = load_config()
    # `hil reward collect`'s and `hil reward train`'s defaults: 40 episodes a slice with the cameras
    # on their mounts and 40 with them moved (camera-pose randomization), 8 epochs.
    data = collect_training_frames(cfg, ("nominal", "tight", "tight-offset"), 40, seed=0)
    good, good_card = train_classifier(data, TrainConfig(target_fpr=0.01))
    # The weak one is weak by its data (it never sees a partial insertion or a near miss as a
    # negative, nor a moved camera) and by what it reads (the frames alone), not by its training:
    # 4 epochs on the cameras-on-their-mounts half (episodes 1–120).
    weak, weak_card = train_classifier(data.subset(data.episode <= 3 * 40),
                                       TrainConfig(epochs=4, target_fpr=0.01, inputs="images",
                                                   exclude_categories=("near_miss", "partial", "almost")))
    paths = {"good": save_classifier(good, good_card, tmp / "good.safetensors"),
             "weak": save_classifier(weak, weak_card, tmp / "weak.safetensors")}
    challenge = build_challenge_set(cfg, episodes=8)
    results = {"good": run_challenge(good, good_card.threshold, challenge, cfg.reward.limits),
               "weak": run_challenge(weak, weak_card.threshold, challenge, cfg.reward.limits)}
    for k in paths:
        write_verdict(paths[k], results[k])
    return {"data": data, "cards": {"good": good_card, "weak": weak_card}, "paths": paths, "results": results,
            "tmp": tmp}


@pytest.mark.slow
def test_collected_frames_carry_labels_categories_and_the_label_policy(classifiers, tmp_path):
    data = classifiers["data"]
    assert data.images.shape[1:] == (2, 64, 64, 3) and data.images.dtype == np.uint8
    counts = {c: int((data.category == i).sum()) for i, c in enumerate(CATEGORIES)}
    assert all(counts[c] > 0 for c in ("success", "reset", "partial", "near_miss", "free"))
    assert np.all(data.label[data.category == CATEGORIES.index("success")] == 1)
    assert data.label.sum() == counts["success"]
    data.save(tmp_path / "f.safetensors")
    back = type(data).load(tmp_path / "f.safetensors")
    assert back.data_hash() == data.data_hash() and "evaluator" in back.label_policy
    # half the episodes with the cameras moved, said in the frames file and in the classifier's card
    assert "cameras on their mounts" in back.collection and "cameras moved by U(±15 mm)" in back.collection
    assert classifiers["cards"]["good"].train["collection"] == data.collection
    assert len(np.unique(data.episode)) == 2 * 3 * 40  # two collections, no episode id shared


@pytest.mark.slow
def test_threshold_meets_the_target_fpr_on_held_out_data(classifiers):
    card = classifiers["cards"]["good"]
    assert card.held_out["fpr"] <= card.target_fpr and card.held_out["negatives"] > 500
    # the held-out split has moved cameras in half its episodes: successes there are the hard ones
    assert card.held_out["tpr"] > 0.45
    assert classifiers["results"]["good"]["categories"]["held_out"]["tpr"] >= 0.9  # cameras on their mounts


@pytest.mark.slow
def test_the_challenge_set_admits_the_good_classifier_and_rejects_the_weak_one(classifiers):
    good, weak = classifiers["results"]["good"], classifiers["results"]["weak"]
    assert good["admitted"], good["categories"]
    # at the commands' defaults it reads the TCP's height beside the frames and finds the successes
    # of every perturbed category, the moved cameras' among them (the frames alone: 0.2-0.4)
    assert classifiers["cards"]["good"].inputs == "images+height"
    assert classifiers["cards"]["good"].proprio_fields == ("tcp_height_m",)
    for name in ("camera_shift", "lighting", "occlusion", "sensor_drift"):
        assert good["categories"][name]["positives"] >= 20 and good["categories"][name]["tpr"] >= 0.8, name
    assert not weak["admitted"]
    assert not weak["categories"]["partial"]["pass"]  # it never saw partial insertions as negatives
    assert admission(classifiers["paths"]["good"])["admitted"]
    with pytest.raises(AdmissionError, match="not admitted"):
        admission(classifiers["paths"]["weak"])


@pytest.mark.slow
def test_a_block_refuses_an_unadmitted_or_changed_classifier(classifiers, tmp_path):
    from hil.app.block import BlockError, run_block

    with pytest.raises(BlockError, match="refused.*not admitted"):
        run_block(None, tmp_path / "b1", [f"reward.classifier={classifiers['paths']['weak']}"])
    changed = tmp_path / "changed.safetensors"
    changed.write_bytes(classifiers["paths"]["good"].read_bytes() + b" ")
    (tmp_path / "changed.challenge.json").write_text(
        classifiers["paths"]["good"].with_suffix(".challenge.json").read_text())
    with pytest.raises(BlockError, match="changed after its challenge"):
        run_block(None, tmp_path / "b2", [f"reward.classifier={changed}"])
    assert not (tmp_path / "b1" / "learner").exists()  # nothing started,
    assert not (tmp_path / "b1" / "eval").exists()  # not even the baseline's evaluation (minutes of cell time)


@pytest.mark.slow  # it needs the trained classifiers (the fixture: ~2.5 min)
def test_a_sparse_reward_refuses_a_classifier_that_misses_successes_in_a_challenge_category(classifiers, tmp_path):
    import json as js

    from hil.app.block import BlockError, run_block

    clf = tmp_path / "clf.safetensors"
    clf.write_bytes(classifiers["paths"]["good"].read_bytes())
    clf.with_suffix(".card.json").write_text(classifiers["paths"]["good"].with_suffix(".card.json").read_text())
    result = js.loads(js.dumps(classifiers["results"]["good"]))
    for r in result["categories"].values():
        r["tpr"] = None if r["tpr"] is None else 0.9
    # admitted (above reward.limits.min_tpr, 0.6), yet below the sparse reward's floor (0.8)
    result["categories"]["camera_shift"]["tpr"] = 0.7
    write_verdict(clf, result)
    sets = [f"reward.classifier={clf}", "reward.sparse=true"]
    with pytest.raises(BlockError, match=r"reward.sparse.*camera_shift 0.70"):
        run_block(None, tmp_path / "b1", sets)
    # a floor of 0.1 lets it pass this check: the block then stops at the next input, a missing image encoder
    with pytest.raises(BlockError, match="no such file"):
        run_block(None, tmp_path / "b2", [*sets, "reward.limits.sparse_min_tpr=0.1",
                                          f"vision.encoder={tmp_path / 'none.safetensors'}",
                                          'cell.cameras.names=["front", "wrist"]'])
    assert not (tmp_path / "b1" / "eval").exists() and not (tmp_path / "b2" / "eval").exists()


@pytest.mark.slow
def test_the_runtime_classifier_reads_the_tcp_height_after_the_step(classifiers):
    from hil.cell.layout import state_slice
    from hil.rewards.runtime import ClassifierReward

    data = classifiers["data"]
    rt = ClassifierReward(classifiers["paths"]["good"], load_config().reward, "a0")
    i = int(np.flatnonzero(data.label == 1)[0])  # a success frame, the cameras on their mounts
    frames = {"front": data.images[i, 0], "wrist": data.images[i, 1]}
    state = np.zeros(25, np.float32)
    z = state_slice("tcp_pos").start + 2
    state[z] = data.proprio[i, 0]
    state[state_slice("wrench")] = data.proprio[i, 1:]
    inserted = rt.probability(frames, state)
    assert inserted >= rt.threshold
    state[z] += 0.05  # the same frames with the TCP 5 cm higher: not inserted
    assert rt.probability(frames, state) < rt.threshold < inserted


@pytest.mark.slow
def test_the_ambiguity_event_fires_on_a_constructed_conflict(classifiers):
    from hil.rewards.runtime import ClassifierReward

    rt = ClassifierReward(classifiers["paths"]["good"], load_config().reward, "a0")
    thr = rt.threshold
    assert rt.observe(1, 1, 0.05, False, 0.1) is False and not rt.events
    rt.observe(1, 2, 0.5, False, 0.2)  # inside the (0.3, 0.7) band
    rt.observe(1, 3, 0.55, False, 0.3)  # still inside: one event per entry
    rt.end_episode(1, 3, min(1.0, thr + 0.01), False, 0.3)  # classifier says success, evaluator no
    kinds = [e.kind for e in rt.drain_events()]
    assert kinds == ["ambiguity_band", "episode_conflict"]


@pytest.mark.slow
def test_actor_logs_classifier_and_the_learner_refuses_other_reward_versions(classifiers, tmp_path):
    from hil.records import count_mcap_steps
    from hil.messages import TransitionBatch
    from hil.records import read_episode
    from hil.rewards.runtime import reward_version
    from inproc import run_in_process_block

    cfg = load_config(overrides=[
        "cell.slice=nominal", "actor.mode=residual", "learner.warmup_transitions=50", "learner.utd=1",
        "learner.batch_size=32", "learner.hidden=[32, 32]", f"reward.classifier={classifiers['paths']['good']}",
        'cell.cameras.names=["front", "wrist"]'])
    version = reward_version(cfg)
    assert version != reward_version(replace(cfg, reward=replace(cfg.reward, classifier="")))
    counters, statuses = run_in_process_block(cfg, tmp_path, [("a0", tmp_path / "a0", 60, 0)])
    assert counters["reward_version"] == statuses[0]["reward_version"] == version
    assert counters["received"] == count_mcap_steps(tmp_path / "a0")[0]
    steps = [s for f in sorted((tmp_path / "a0" / "episodes").glob("*.mcap")) for s in read_episode(f)[0]]
    assert all(0.0 <= s["classifier_prob"] <= 1.0 and s["reward_version"] == version for s in steps)
    assert statuses[0]["classifier_steps"] == len(steps)
    # with cameras, the frames are in the MCAP too (foxglove.RawImage), and the rerun view shows them
    from hil.budgets.viz import write_rerun
    from hil.records import CAMERA_TOPIC, read_topics

    files = sorted((tmp_path / "a0" / "episodes").glob("*.mcap"))
    frames = [m for f in files for m in read_topics(f)[CAMERA_TOPIC]]
    # every step's next frames and each episode's reset frames (at time 0)
    assert len(frames) == 2 * (len(steps) + len(files)) and {m["frame_id"] for m in frames} == {"front", "wrist"}
    (tmp_path / "actors").mkdir()
    (tmp_path / "a0").rename(tmp_path / "actors" / "a0")
    write_rerun(tmp_path, str(tmp_path / "v.rrd"))
    assert (tmp_path / "v.rrd").read_bytes()[:4] == b"RRF2" and (tmp_path / "v.rrd").stat().st_size > 100_000

    # a batch under another reward version is refused by the learner and never reaches replay
    from hil.learner.service import LearnerService
    from hil.transport import Bus

    bus = Bus()
    service = LearnerService(cfg, tmp_path / "l2", bus.transport(), 25 + 4 + 4, 4)
    n = 3
    z = np.zeros((n, 33), np.float32)
    batch = TransitionBatch("a9", 1, 0, z, z, np.zeros((n, 4), np.float32), np.zeros(n, np.float32),
                            *[np.zeros(n, np.uint8)] * 4, np.ones(n, np.int64), np.arange(n, dtype=np.int64),
                            reward_version="r-other")
    bus.transport().publish(service.keys.transitions("a9"), batch.to_bytes())
    assert service.drain() == 0 and service.rejections.counts["reward_version"] == 1
    assert service.replay.received == 0


@pytest.mark.slow
def test_a_sparse_block_pays_one_success_per_episode_and_its_demos_are_the_classifiers_too(classifiers, tmp_path):
    """HIL-SERL's sparse episode on real MuJoCo frames, the admitted classifier and the learner: 1 at
    the classifier's first success, which ends the learner's episode (the cell's later steps stay
    out of replay); the demos relabeled the same way instead of carrying the shaped terms."""
    from hil.actors.evaluate import record_demos
    from hil.budgets.arms.sources import load_sources
    from hil.budgets.evidence import replay_stage
    from hil.records import read_episode, read_frames, read_topics
    from hil.rewards.runtime import ClassifierReward
    from inproc import run_in_process_block

    clf = classifiers["paths"]["good"]
    cfg = load_config(overrides=[
        "cell.slice=nominal", "actor.mode=residual", "learner.warmup_transitions=50", "learner.utd=1",
        "learner.batch_size=32", "learner.hidden=[32, 32]", f"reward.classifier={clf}", "reward.sparse=true",
        'cell.cameras.names=["front", "wrist"]'])
    assert record_demos(cfg, tmp_path / "demos", 2, seed=7) == 2
    cfg = replace(cfg, block=replace(cfg.block, demos=str(tmp_path / "demos")))
    model = ClassifierReward(clf, cfg.reward, "test")
    fired_at = []  # per demo: the first step the classifier calls a success, from its recorded frames
    for f in sorted((tmp_path / "demos").glob("*.mcap")):
        steps, _ = read_episode(f)
        assert steps[-1]["reward"] > 1.0  # recorded with the shaped terms (the success term's 5)
        frames = read_frames(read_topics(f))
        probs = [model.probability(frames[int(s["cell_time_s"] * 1e9)], np.asarray(s["next_obs"])) for s in steps]
        fired_at.append(next(i for i, p in enumerate(probs) if p >= model.threshold))
    # The evaluator asks for 3 mm more than the classifier learned (a classifier that fires early,
    # as on a jammed peg): the cell's episodes go on past the learner's.
    cfg = replace(cfg, cell=replace(cfg.cell, evaluator=replace(cfg.cell.evaluator, success_depth_m=0.021)))
    counters, statuses = run_in_process_block(cfg, tmp_path, [("a0", tmp_path / "a0", 120, 0)])
    assert counters["demo_size"] == sum(i + 1 for i in fired_at)  # each demo ends at the classifier's success
    arm_rows, uses = load_sources(tmp_path, cfg, ("demos",))  # the offline arms read the same labels
    assert uses[0]["transitions"] == counters["demo_size"] and arm_rows["reward"].sum() == len(fired_at)

    episodes = [read_episode(f) for f in sorted((tmp_path / "a0" / "episodes").glob("*.mcap"))]
    after_end = 0
    for steps, _ in episodes:
        rewards = [s["reward"] for s in steps]
        assert sum(rewards) <= 1.0 and set(rewards) <= {0.0, 1.0}  # never more than one success paid
        ends = [i for i, s in enumerate(steps) if s["learner_terminal"]]
        first = next((i for i, s in enumerate(steps) if s["classifier_prob"] >= model.threshold), None)
        assert ends == ([] if first is None else [first]) and rewards[first or 0] == float(first is not None)
        assert [s["after_learner_end"] for s in steps] == [first is not None and i > first for i in range(len(steps))]
        after_end += sum(s["after_learner_end"] for s in steps)
    assert after_end > 0 and statuses[0]["after_learner_end_steps"] == after_end
    assert statuses[0]["classifier_ended_early"] >= 1
    assert counters["received"] == sum(len(s) for s, _ in episodes) - after_end  # the rest is the learner's
    (tmp_path / "actors").mkdir()
    (tmp_path / "a0").rename(tmp_path / "actors" / "a0")
    stage_a = replay_stage(tmp_path, cfg.cell.reward, None, True, model.threshold)
    assert stage_a["reward_recomputed_mismatches"] == 0 and stage_a["masking_mismatches"] == 0
    assert stage_a["quarantined_steps_in_replay"] == 0  # the steps after the end are not in replay
