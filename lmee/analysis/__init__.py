"""Experiment against model: operation end points and the paper's claim (``endpoints``),
identification of the hand from its runs and the claim's sensitivity (``identify``)."""
