"""Real face motion from talking-face video: decode, track (MediaPipe Face Landmarker), turn into targets.

    decode.py    video frames and the audio track (PyAV)                       I/O
    tracker.py   the face tracker and its model file (MediaPipe Tasks API)     I/O
    geometry.py  head pose removed, the tracked lip opening, resampling         pure
    targets.py   tracked faces → ARKit weights on a template, two ways         pure
    importer.py  ``speechmesh import-video``: folders of clips → a manifest    orchestration

MediaPipe and PyAV are an optional extra (``pip install speechmesh[video]``): nothing in the serving
runtime imports this package.
"""
