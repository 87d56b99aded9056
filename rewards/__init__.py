"""hil.rewards — the learned success classifier: frames (collect), classifier (train),
challenge (admission), runtime (the actor's classifier reward and ambiguity events)."""
