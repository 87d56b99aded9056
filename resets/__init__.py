"""hil.resets — the reset-owner state machine, its ledger and the reset side's faults."""
