"""The evaluation harness: in-process missions, footage camera, trackers, demo, evaluate, reports."""
