"""hil.learner — the learner process: replay, RLPD, checkpoints, behaviour cloning."""
