"""Range intake and tracking over time: epochs, the Tracker, fleets, link calibration."""
