"""From camera frames to the object's pose: the blob and its second moments (``blob``),
pixels to the hand's frame (``calibration``), and a run file's path (``extract``)."""
