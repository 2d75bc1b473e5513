"""From images to needle points: cameras, calibration files and triangulation."""
