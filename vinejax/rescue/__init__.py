"""Finding a voice in rubble: detection, evidence over time, several sources, tracks, listening.

Built on the SRP engine of :mod:`vinejax.srp`, in near field (positions) and far field
(directions). One submodule per concept:

- :mod:`vinejax.rescue.detect`: per-frame activity score and a threshold calibrated for a
  stated false-alarm rate on noise-only input.
- :mod:`vinejax.rescue.evidence`: SRP evidence accumulated over windows of detected
  frames, the estimate from the accumulated map and its calibrated uncertainty region.
- :mod:`vinejax.rescue.sources`: several sources per window (find a peak, suppress it,
  search again until the next peak is not detected).
- :mod:`vinejax.rescue.track`: constant-velocity Kalman tracks with gating, birth, death
  and assignment.
- :mod:`vinejax.rescue.listen`: a beamformer aimed at an estimate or a track.
- :mod:`vinejax.rescue.scenes`: simulated rescue scenes (rooms, speech, knocks, noise)
  for tests and benchmarks.

Each submodule adds its public names below (one import line each).
"""

from __future__ import annotations

from vinejax.rescue.detect import Detector, OnlineDetector, activity_score, calibrate_detector
from vinejax.rescue.engine import EvidenceEngine, make_engine
from vinejax.rescue.evidence import (
    FrameEvidence,
    Region,
    WindowEstimate,
    evidence_from_frames,
    frame_evidence,
    integrate,
)
from vinejax.rescue.listen import beam_delays, delay_and_sum, target_at, write_listen
from vinejax.rescue.scenes import Scene, moving_scene, static_scene
from vinejax.rescue.sources import SourceEstimate, find_sources
from vinejax.rescue.track import Track, Tracker, TrackPath, assign, chi2_quantile, wrap_angle

__all__: list[str] = []
__all__ += ["Detector", "OnlineDetector", "activity_score", "calibrate_detector"]  # detect
__all__ += ["FrameEvidence", "Region", "WindowEstimate", "evidence_from_frames", "frame_evidence"]
__all__ += ["integrate", "SourceEstimate", "find_sources"]
__all__ += ["EvidenceEngine", "make_engine"]  # engine: one geometry's jitted evidence pass
__all__ += ["beam_delays", "delay_and_sum", "target_at", "write_listen"]
__all__ += ["Track", "Tracker", "TrackPath", "assign", "chi2_quantile", "wrap_angle"]
__all__ += ["Scene", "moving_scene", "static_scene"]  # scenes (simulated rescue scenes)
