"""The service around the pipeline: sources, capture, the loop, recording and replay.

``sources`` opens cameras, files and the synthetic scene (``mjpeg_http`` reads MJPEG over
HTTP, decoding only the frames taken); ``faults`` wraps a source to rehearse failures;
``capture`` runs a source in its thread; ``service`` is `companion run`;
``recording`` and ``replay`` write and re-run a dive; ``sdnotify`` talks to systemd.
"""
