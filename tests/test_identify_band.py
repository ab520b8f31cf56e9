"""The hand at the edge of reach that the fit from the configured start stopped short of (issue
37): found by starting again from the band of hands. Its own file, so that it runs beside
tests/test_identify_edges.py on the other core (pytest-xdist runs a file on one worker)."""

from __future__ import annotations

import pytest

from test_identify_edges import check_found_from_the_configured_start


@pytest.mark.slow
def test_a_hand_the_configured_start_stops_short_of_is_found_from_the_band():
    """L 60 mm, d_fi 5 mm, W_fi − d_fi 0.5 mm wide of a + W/2: the tips reach the object by
    ~2.0 mm at 2.4 deg. From the configured hand the descent stops with d_fi 0.97 mm and W_fi
    1.09 mm off (chi2/nu 26); started again from the band, the fit finds it."""
    check_found_from_the_configured_start((60.0, 5.0, 0.5))
