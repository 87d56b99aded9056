"""Reset-owner state machine (Hypothesis stateful test), fault injection in real blocks,
quarantine and the learner's training freeze."""

from pathlib import Path

import pytest
from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from hil.config import load_config
from hil.resets.fsm import RESET_TABLE, ResetFSM, ResetViolation

FAULT_STATES = [s for s in RESET_TABLE if s != "task_reset"]


class ResetMachine(RuleBasedStateMachine):
    """Random faults, takeovers, E-stops, episode ends and completion checks."""

    def __init__(self):
        super().__init__()
        self.fsm = ResetFSM("a0")
        self.episode = 0
        self.opened = 0  # resets entered
        self.closed = 0  # resets ended in evidence or their failure action

    @precondition(lambda self: self.fsm.state == "idle" and not self.fsm.estop)
    @rule()
    def start(self):
        self.episode += 1
        self.fsm.start_episode(self.episode)

    @rule(state=st.sampled_from(FAULT_STATES))
    def fault(self, state):
        if self.fsm.state == "idle":
            return  # nothing runs: no fault to detect
        was_open, actions = self.fsm._open_reset, len(self.fsm.failure_actions)
        self.fsm.fault(state, "injected")
        if self.fsm._open_reset != was_open:
            self.opened += 1
            if was_open is not None:  # the interrupted reset ended in its failure action
                assert self.fsm.failure_actions[actions:] == [(was_open, RESET_TABLE[was_open].failure_action)]
                self.closed += 1

    @rule()
    def episode_end(self):
        if self.fsm.state == "running":
            self.fsm.end_episode("end")
            self.opened += 1

    @rule(holds=st.booleans())
    def takeover(self, holds):
        try:
            self.fsm.set_operator(holds)
        except ResetViolation:
            assert self.fsm.state != "running" or self.fsm.estop

    @rule(latched=st.booleans())
    def estop(self, latched):
        self.fsm.set_estop(latched)

    @rule(ok=st.booleans())
    def complete(self, ok):
        if self.fsm.state in RESET_TABLE and not self.fsm.estop:
            outcome = self.fsm.complete(ok)
            assert outcome == ("completed" if ok else RESET_TABLE[self.fsm.events[-1].src].failure_action) or ok
            assert self.fsm.state == ("idle" if ok else "safe_hold")
            self.closed += 1
            if not ok:
                self.fsm.release_hold("reviewed")

    @rule(action=st.sampled_from(["policy", "operator", "retract", "validated_retreat", "documented_recovery",
                                  "bounded_probe", "replace_object"]))
    def act(self, action):
        allowed = self.fsm.policy_may_act() if action == "policy" else None
        try:
            self.fsm.check(action)
            acted = True
        except ResetViolation:
            acted = False
        if action == "policy":
            assert acted == allowed
            assert not acted or (self.fsm.state == "running" and not self.fsm.operator_holds and not self.fsm.estop)
        elif acted and action != "operator":
            assert action in RESET_TABLE[self.fsm.state].allowed and not self.fsm.estop

    @invariant()
    def exactly_one_owner(self):
        owner = self.fsm.owner
        assert isinstance(owner, str) and owner
        holders = [self.fsm.estop, self.fsm.operator_holds, self.fsm.state == "running" and not self.fsm.operator_holds
                   and not self.fsm.estop]
        assert sum(holders) <= 1  # E-stop, operator and policy never hold the robot together

    @invariant()
    def every_reset_is_open_or_closed(self):
        open_now = 1 if self.fsm._open_reset is not None else 0
        assert self.opened == self.closed + open_now
        assert (self.fsm._open_reset is not None) == (self.fsm.state in RESET_TABLE)


ResetMachine.TestCase.settings = settings(max_examples=150, stateful_step_count=40, deadline=None)
test_reset_state_machine = ResetMachine.TestCase


def _block_cfg(*extra):
    return load_config(overrides=[
        "cell.slice=nominal", "actor.mode=residual", "learner.warmup_transitions=50", "learner.utd=1",
        "learner.batch_size=32", "learner.hidden=[32, 32]", *extra])


@pytest.mark.slow
def test_each_injected_fault_in_a_block_gives_its_state_owner_and_ledger_entry(tmp_path: Path):
    from hil.records import count_mcap_steps
    from hil.records import RESET_EVENT_TOPIC, RESET_TOPIC, read_topics
    from hil.resets.ledger import reset_ledger
    from inproc import run_in_process_block

    cfg = _block_cfg('resets.schedule=["2:jam", "3:force_spike", "4:camera_freeze", "5:calibration_drift", '
                     '"6:reward_ambiguity"]')
    counters, statuses = run_in_process_block(cfg, tmp_path, [("a0", tmp_path / "a0", 300, 0)])
    st_ = statuses[0]
    by_episode = {r["episode"]: r for r in st_["resets"]}
    expected = {2: ("jam", "safety_owner"), 3: ("protective_stop", "vendor_procedure_owner"),
                4: ("camera_fault", "calibration_owner"), 5: ("camera_fault", "calibration_owner"),
                6: ("reward_ambiguity", "evaluator_owner")}
    for ep, (state, owner) in expected.items():
        assert (by_episode[ep]["state"], by_episode[ep]["owner"]) == (state, owner), by_episode[ep]
        topics = read_topics(sorted((tmp_path / "a0" / "episodes").glob("*.mcap"))[ep - 1])
        assert topics[RESET_TOPIC][0]["state"] == state  # in the episode's MCAP
        assert [(e["src"], e["dst"]) for e in topics[RESET_EVENT_TOPIC]][:1] == [("running", state)]
    assert by_episode[1]["state"] == "task_reset" and by_episode[1]["owner"] == "reset_fsm"
    assert by_episode[2]["manual_contact"] and by_episode[4]["quarantined"] and by_episode[5]["quarantined"]
    ledger = reset_ledger(st_["resets"], st_["episodes"])
    assert ledger["by_state"]["camera_fault"]["quarantined_episodes"] == 2
    assert ledger["by_state"]["jam"]["count"] == 1 and ledger["reset_minutes"] > 0
    # quarantined episodes never reach the learner: what it received is MCAP minus them
    steps = count_mcap_steps(tmp_path / "a0")[0]
    assert st_["quarantined_steps"] > 0
    assert counters["received"] == steps - st_["quarantined_steps"]
    learner_eps = set()
    import safetensors.numpy as stnp
    for seg in sorted((tmp_path / "learner" / "replay").glob("seg-*.safetensors")):
        learner_eps.update(int(e) for e in stnp.load_file(str(seg))["episode"])
    assert not learner_eps & {4, 5}
    # the reward ambiguity froze the learner until the adjudication
    assert counters["freezes"] == 1 and counters["frozen_s"] > 0 and not counters["frozen_now"]
    assert st_["human_charges"]["reset"] > 0 and st_["human_charges"]["labeling"] > 0


def test_a_reward_ambiguity_freeze_stops_updates_until_adjudicated(tmp_path: Path):
    import numpy as np

    from hil.learner.service import LearnerService
    from hil.messages import TrainingFreeze, TransitionBatch
    from hil.rewards.runtime import reward_version
    from hil.transport import Bus

    cfg = _block_cfg("learner.warmup_transitions=10")
    bus = Bus()
    service = LearnerService(cfg, tmp_path / "l", bus.transport(), 33, 4)
    pub = bus.transport()
    n = 40
    rng = np.random.default_rng(0)
    z = rng.normal(size=(n, 33)).astype(np.float32)
    batch = TransitionBatch("a0", 1, 0, z, z, np.zeros((n, 4), np.float32), np.zeros(n, np.float32),
                            *[np.zeros(n, np.uint8)] * 4, np.ones(n, np.int64), np.arange(n, dtype=np.int64),
                            reward_version=reward_version(cfg))
    pub.publish(service.keys.freeze, TrainingFreeze("a0", 1, True, "ambiguous").to_bytes())
    pub.publish(service.keys.transitions("a0"), batch.to_bytes())
    for _ in range(5):
        service.step()
    assert service.frozen and service.agent.critic_updates == 0 and service.replay.received == n
    pub.publish(service.keys.freeze, TrainingFreeze("a0", 1, True, "ambiguous").to_bytes())  # a re-send
    service.step()
    assert service.freezes == 1  # the same seq again is the same freeze
    pub.publish(service.keys.freeze, TrainingFreeze("a0", 2, False, "adjudicated").to_bytes())
    pub.publish(service.keys.freeze, TrainingFreeze("a0", 1, True, "ambiguous").to_bytes())  # late, overtaken
    service.step()
    assert not service.frozen and service.agent.critic_updates > 0 and service.freezes == 1
