"""Recordings of an arm: what its keys carried, in MCAP, read back for replay and plots.

``armd record`` writes one (:mod:`armd.recording.record`), ``armd replay``
plays one back on the arm (:mod:`armd.recording.replay`), ``armd plot``
draws one (:mod:`armd.recording.plot`); :mod:`armd.recording.file` is the file
format both sides share.
"""
