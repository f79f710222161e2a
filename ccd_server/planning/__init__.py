"""Planning on the fuzzy map (pure): the per-robot cost field and the replanning decisions."""
