"""The coordinator process: CaptureRequest -> Trigger, CaptureStatus; owns the catalogue (DESIGN §7 operations).
"""
