"""Operating a lab: the campaign queue and its worker, schedules, the rig lock, notifications."""
