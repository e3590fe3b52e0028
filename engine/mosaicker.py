"""Frames in, position estimates and a growing mosaic out: imaging, registration and mosaic composed over a sequence.

The paper integrates the shift between each frame and the one before it, so every frame adds its registration
error to the position and the error random-walks. Here each frame is registered against a keyframe, the last
accepted frame that the probe has moved at least keyframe_shift_px away from; while the probe stays within that
distance, every frame is measured against the same keyframe and adds no error at all, and along a scan the number of
integrated steps drops by keyframe_shift_px / (shift per frame) (about 4x at 1 mm/s and 120 fps).

A frame whose registration against the keyframe is a ridge (only lines shared: a brick wall's mortar, parallel
fibres) is registered against the last accepted frame instead, around the same prediction: nearer the probe, it
shares more of the frame, and with it more of what crosses the lines.

A frame whose registration is rejected (dark, saturated, featureless, weak or ambiguous peak, disagreeing with the
commanded motion) neither moves the measured position nor enters the mosaic. The estimate bridges it with the
prediction: the commanded motion where the engine knows it, plus the recent motion the commands did not explain
(extrapolated at its rate, per second of the frames' acquisition times so that frames the camera dropped do not
skew it, and over at most max_extrapolation_s: tissue does not keep moving in a straight line; with no command, that
is the whole recent motion). The next frame is registered against the same keyframe with the motion accumulated over
the gap as the prediction, so a run of bad frames never resets anything. A gap across which the probe went beyond any
reference frame's reach, onto tissue the mosaic does not hold yet, is bridged by the commanded motion: the frame is
placed at the prediction and the track goes on from it.
After max_bridge_frames consecutive rejections the track is declared lost (the engine faults on that); if frames
become usable again, the next good one is re-anchored at the bridged position when the commanded motion bridged the
gap. With no command (an offline replay) the bridged position is only a guess, so the track stays lost, and its
frames rejected, until one relocates on the mosaic.

Before registration, each working frame is divided by the bundle's fixed pattern as estimated from the scan so far
(engine/fixed_pattern.py; not when the pipeline has a flat field, which removes it already); the frames kept as
registration references are brought to each new estimate, so a frame and its reference always carry the same
correction. A frame that matches nothing, after a frame that was rejected too, and does not even match the frame
just before (or only through the pattern) is rejected as no_texture: the tissue shows no detail at the probe's scale.
Once the probe has travelled beyond the last accepted frame's reach at its recent speed, or the track is lost, a
frame is only looked for in the mosaic: registering against an old reference could only find a look-alike.

Global positioning (engine.global_positioning, on unless its config says otherwise): every keyframe, re-anchoring and
frame is also told to the track's pose graph; the windowed solve's correction of the newest keyframe moves the live
track (so the next frames and the servo follow it), and refine() / keyframe_mosaic() give the refined positions and
the mosaic composed from them at the end of a scan.

Coordinates: the mosaic (image) frame, um, x right and y down, origin at the first accepted frame's centre.

Over 400 lines because registering one frame is one decision taken in order (window, whole frame, mosaic, command,
texture, pose graph) over the same track state (keyframe, last measurement, commanded motion since, unexplained
rate, fixed-pattern correction); split apart, each step would need the whole state passed to it.
"""

from __future__ import annotations

import logging
import weakref
from dataclasses import dataclass, replace

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from engine.fixed_pattern import FixedPatternEstimator
from engine.global_positioning import GlobalPositioning, GlobalPositioningConfig, KeyframePositions
from engine.imaging import ImagingPipeline
from engine.mosaic import InsertMode, Mosaic
from engine.overlap_registration import shift_covariance_px2
from engine.ports import Frame
from engine.pose_graph import SolveReport
from engine.registration import Registrar, RegistrationResult, RejectReason, locate_template

log = logging.getLogger(__name__)


class MosaickerConfig(BaseModel):
    """Registration and mosaicking settings (working-pixel units unless named otherwise)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    template_px: int = Field(75, ge=8, le=1000)
    keyframe_shift_px: float = Field(24.0, gt=0, le=60, description="move at least this far before a new keyframe")
    search_radius_px: int = Field(12, ge=2, le=200)
    command_tolerance_px: float = Field(8.0, gt=0, le=200)
    min_quality: float = Field(0.5, gt=0, lt=1)
    max_ambiguity: float = Field(
        0.97,
        gt=0,
        le=1,
        description="rival peak over main peak above which a shift is rejected; along a straight line (a grid "
        "phantom's lines, a fibre) the correlation is a ridge whose texture bumps reach 0.96 of the peak",
    )
    insert_mode: InsertMode = InsertMode.dead_leaf
    tile_px: int = Field(256, ge=16, le=4096)
    dark_fraction: float = Field(0.01, ge=0, lt=1, description="mean signal below this fraction of full scale: dark")
    saturation_fraction: float = Field(
        0.9, gt=0, le=1, description="signal above this fraction of full scale: saturated"
    )
    max_surprise_um_s: float = Field(
        3600.0,
        gt=0,
        le=100_000,
        description="largest departure from the prediction (tissue motion) accepted, per second since the last "
        "accepted frame (30 um a frame at 120 fps)",
    )
    max_extrapolation_s: float = Field(
        0.05, ge=0, le=5, description="longest gap over which the unexplained motion is extrapolated"
    )
    relocalise_radius_px: int = Field(60, ge=4, le=500, description="search radius in the mosaic after a gap")
    max_bridge_frames: int = Field(60, ge=1, le=100_000, description="consecutive rejections before the track is lost")
    fixed_pattern_min_views: int | None = Field(
        8,
        ge=2,
        le=10_000,
        description="views of different tissue averaged before the bundle's fixed pattern, estimated from the frames, "
        "is divided out (engine/fixed_pattern.py); None: never (a flat field, when the pipeline has one, does it)",
    )
    commands_may_be_untold: bool = Field(
        False,
        description="frames without a commanded shift may come from a probe moving under commands the mosaicker is "
        "not told (the engine before phi is calibrated: its commands cannot yet be put in the image frame): a lost "
        "track is then re-anchored at its predicted position, and a zero-shift peak the coarse content cannot "
        "confirm is not taken for the fixed pattern for want of a command. An offline replay (False) keeps a lost "
        "track lost until a frame relocates on the mosaic, and rejects such a peak",
    )
    global_positioning: GlobalPositioningConfig = GlobalPositioningConfig()


@dataclass(frozen=True, slots=True)
class FrameEstimate:
    """What one frame told us.

    position_um: probe position in the mosaic frame after this frame (measured, or bridged when not accepted).
    shift_um: measured displacement from the reference frame (keyframe or last accepted; None if not measured).
    anchored: the track (re)started at this frame, placed where the prediction put it: accepted into the mosaic but
    not a measurement, so the positions that follow are relative to a guess (a fusion must re-reference them).
    """

    seq: int
    t_s: float
    position_um: tuple[float, float]
    shift_um: tuple[float, float] | None
    quality: float | None
    accepted: bool
    reason: RejectReason | None
    bridged: bool
    tracking_lost: bool
    anchored: bool = False


class Mosaicker:
    """Owns the registration state and the mosaic of one scan; not thread-safe (one acquisition thread feeds it)."""

    _TISSUE_CAUSES = frozenset({RejectReason.fixed_pattern, RejectReason.no_texture})
    """Rejections that blame the tissue, not the frame: a run of rejections that began with one keeps its name
    while the track has nothing left to register against."""

    _WINDOW_MISSES = frozenset(
        {
            RejectReason.peak_at_search_edge,
            RejectReason.no_overlap,
            RejectReason.weak_peak,
            RejectReason.disagrees_with_command,
        }
    )

    _NO_TEXTURE_EVIDENCE = frozenset({RejectReason.weak_peak, RejectReason.fixed_pattern})
    """How a frame matches the one just before when the tissue shows nothing above the noise (weak) or above the
    bundle's own pattern (only the pattern matches)."""

    RELOCALISE_MIN_COVERAGE = 0.8
    """Fraction of the searched mosaic region that must hold data for a relocalisation to be tried."""

    UNEXPLAINED_GAIN = 0.5
    """Smoothing of the per-frame motion that the commands do not explain (exponential, per accepted frame)."""

    def __init__(
        self, pipeline: ImagingPipeline, um_per_camera_px: float, config: MosaickerConfig | None = None
    ) -> None:
        self.config = config or MosaickerConfig()
        self._pipeline = pipeline
        self.um_per_px = pipeline.um_per_working_px(um_per_camera_px)
        self._registrar: Registrar | None = None
        min_views = self.config.fixed_pattern_min_views
        self.fixed_pattern: FixedPatternEstimator | None = (
            FixedPatternEstimator(pipeline.mask, min_views=min_views)
            if min_views is not None and not pipeline.has_flat
            else None
        )
        self._global: GlobalPositioning | None = None
        self.mosaic = Mosaic(self.um_per_px, tile_px=self.config.tile_px, mode=self.config.insert_mode)
        self._canvases: weakref.WeakKeyDictionary[Mosaic, int] = weakref.WeakKeyDictionary({self.mosaic: 0})
        """The number of each mosaic this track has filled that someone still holds (a keyframe's canvas number):
        weak, so that a mosaic the engine has let go of (engine.scan_controller keeps the newest scans) is freed."""
        self._canvas_count = 1
        self._keyframe: np.ndarray | None = None
        self._last_image: np.ndarray | None = None
        self._previous_image: np.ndarray | None = None  # the frame just before, accepted or not: the texture check
        self._previous_rejected = False
        self.last_processed: np.ndarray | None = None
        """The working image of the frame added last (what was inserted, when it was)."""
        self._key_position_um = np.zeros(2)
        self._measured_um = np.zeros(2)
        self._position_um = np.zeros(2)
        self._commanded_since_um = np.zeros(2)
        self._unexplained_um_s = np.zeros(2)
        self._last_accepted_t_s: float | None = None
        self._consecutive_rejects = 0
        self._run_cause: RejectReason | None = None
        """Why the current run of rejections began: the tissue's fixed pattern or lack of texture, if so."""
        self._pending_insert: tuple[np.ndarray, np.ndarray, tuple[float, float], int] | None = None
        self.frames = 0
        self.rejected = 0

    def _make_registrar(self, pixels: np.ndarray) -> Registrar:
        """Registration thresholds in the pipeline's units: camera counts above the background.

        A saturated camera pixel reads saturation_fraction of full scale before the background is subtracted, so in
        the working frame its level is a map: the pipeline's output for a frame that is uniformly at that level.
        """
        full_scale = float(np.iinfo(pixels.dtype).max)
        saturated = np.full(pixels.shape, round(self.config.saturation_fraction * full_scale), pixels.dtype)
        return Registrar(
            template_px=self.config.template_px,
            working_px=self._pipeline.working_px,
            search_radius_px=self.config.search_radius_px,
            command_tolerance_px=self.config.command_tolerance_px,
            min_quality=self.config.min_quality,
            max_ambiguity=self.config.max_ambiguity,
            dark_level=self.config.dark_fraction * full_scale,
            saturation_level=self._pipeline.process(saturated),
            uncommanded_zero_is_pattern=not self.config.commands_may_be_untold,
        )

    @property
    def position_um(self) -> tuple[float, float]:
        return float(self._position_um[0]), float(self._position_um[1])

    @property
    def tracking_lost(self) -> bool:
        return self._consecutive_rejects > self.config.max_bridge_frames

    def new_mosaic(self) -> Mosaic:
        """Start a fresh mosaic canvas (a new scan) in the same frame, keeping the registration track."""
        self.finish_insert()
        self.mosaic = Mosaic(self.um_per_px, tile_px=self.config.tile_px, mode=self.config.insert_mode)
        self._canvases[self.mosaic] = self._canvas_count
        self._canvas_count += 1
        if self._global is not None and self._keyframe is not None:
            self._global = self._global.restarted(self._keyframe, self._canvas(False))
        return self.mosaic

    def add(
        self,
        frame: Frame,
        commanded_shift_um: tuple[float, float] | None = None,
        insert: bool = True,
        *,
        defer_insert: bool = False,
    ) -> FrameEstimate:
        """Process, register and (with insert) add one frame to the mosaic; insert=False only tracks the probe.

        defer_insert: the frame goes into the mosaic at finish_insert() (or the next add), so that a caller who needs
        the estimate first (the servo) has it one mosaic insertion sooner.

        commanded_shift_um: the probe motion commanded since the previous frame, already mapped into the mosaic frame
        (the engine knows the plan and its calibration); None when unknown (offline replay). The prediction of where
        the frame lies is the last measurement plus the commanded motion since, plus the motion the commands did not
        explain (tissue drag and motion, or the whole motion when nothing is commanded) extrapolated at its recent
        rate; only a known command is used to reject a frame that disagrees with it.
        """
        self.finish_insert()
        estimate = self._register(frame, commanded_shift_um, insert)
        self._previous_rejected = not estimate.accepted
        if not defer_insert:
            self.finish_insert()
        return estimate

    def finish_insert(self) -> bool:
        """Insert the frame whose insertion add() deferred; whether there was one."""
        pending, self._pending_insert = self._pending_insert, None
        if pending is None:
            return False
        image, mask, position_um, seq = pending
        self.mosaic.insert(image, mask, position_um, seq=seq)
        return True

    def _register(self, frame: Frame, commanded_shift_um: tuple[float, float] | None, insert: bool) -> FrameEstimate:
        image = self._pipeline.process(frame.pixels)
        if self.fixed_pattern is not None:
            # Only frames that go into a mosaic (a scan) teach the estimate: between scans (a calibration sweeping
            # the same tissue back and forth, an approach, a rest) the views are not of different tissue, and the
            # estimate would take in the tissue itself.
            regain = self.fixed_pattern.update(image) if insert else None
            if regain is not None:
                self._recorrect_references(regain)
            image = self.fixed_pattern.correct(image)
        self.last_processed = image
        previous_image, self._previous_image = self._previous_image, image
        previous_rejected = self._previous_rejected
        mask = self._pipeline.mask
        if self._registrar is None:
            self._registrar = self._make_registrar(frame.pixels)
            if self.config.global_positioning.enabled:
                self._global = GlobalPositioning(self.config.global_positioning, mask, self.um_per_px)
        registrar = self._registrar
        self.frames += 1
        commanded = commanded_shift_um is not None
        if commanded:
            self._commanded_since_um += np.asarray(commanded_shift_um, dtype=float)
        since_s = 0.0 if self._last_accepted_t_s is None else max(frame.t_acq_s - self._last_accepted_t_s, 0.0)
        predicted_um = (
            self._measured_um
            + self._commanded_since_um
            + self._unexplained_um_s * min(since_s, self.config.max_extrapolation_s)
        )
        if self._keyframe is None or (self.tracking_lost and (commanded or self.config.commands_may_be_untold)):
            return self._anchor(registrar, frame, image, mask, predicted_um, insert)

        reference, reference_um = self._keyframe, self._key_position_um
        result: RegistrationResult | None = None
        if not (self.tracking_lost or self._travelled_beyond_reach(since_s)):
            # Once the track is lost or the probe has travelled beyond the last accepted frame's reach, registering
            # against it or the keyframe could only find a look-alike (a repetitive texture's next crypt or brick),
            # never the frame's own tissue: only the mosaic can place the frame then.
            predicted_px = (predicted_um - self._key_position_um) / self.um_per_px
            result = registrar.register(
                self._keyframe,
                image,
                mask,
                (float(predicted_px[0]), float(predicted_px[1])),
                check_prediction=commanded,
            )
            if (
                result.reason is RejectReason.elongated_peak
                and self._last_image is not None
                and self._last_image is not self._keyframe
            ):
                # Only lines shared with the keyframe (a brick's mortar, fibres): the last accepted frame is nearer
                # the probe, so more of the two frames overlaps, and with it more of what crosses the lines.
                last_px = (predicted_um - self._measured_um) / self.um_per_px
                nearer = registrar.register(
                    self._last_image,
                    image,
                    mask,
                    (float(last_px[0]), float(last_px[1])),
                    check_prediction=commanded,
                )
                if nearer.accepted:
                    reference, reference_um, result = self._last_image, self._measured_um, nearer
        if result is not None and result.reason in self._WINDOW_MISSES:
            # The window around the prediction missed: the probe accelerated, frames were dropped, or the tissue
            # moved in a way the recent motion did not foretell. Search the whole frame, against the last accepted
            # frame (the nearest: most overlap); with a command, accept the result only if the motion it implies is
            # one the tissue can make.
            if self._last_image is not None:
                reference, reference_um = self._last_image, self._measured_um
            result = registrar.register(reference, image, mask, None)
            if result.accepted and commanded:
                surprise_um = float(
                    np.hypot(*(reference_um + np.asarray(result.shift_px) * self.um_per_px - predicted_um))
                )
                if self._pattern_lock(reference_um + np.asarray(result.shift_px) * self.um_per_px, predicted_um):
                    result = replace(result, reason=RejectReason.fixed_pattern)
                elif surprise_um > self.config.max_surprise_um_s * since_s:
                    result = replace(result, reason=RejectReason.disagrees_with_command)
        if result is None or (not result.accepted and result.reason in self._WINDOW_MISSES):
            relocated = self._relocalise(image, predicted_um)
            if relocated is not None and self._pattern_lock(relocated[0], predicted_um):
                relocated, result = None, None if result is None else replace(result, reason=RejectReason.fixed_pattern)
            if relocated is not None:
                return self._accept_relocated(frame, image, mask, relocated, insert)
            if commanded and self._beyond_reach(predicted_um):
                # Across a gap (the pipeline stalled, the camera dropped frames) the probe went further than any
                # reference frame can overlap, onto tissue the mosaic does not hold yet: nothing can be registered,
                # so the known commanded motion places the frame, and the track goes on from it.
                return self._anchor(registrar, frame, image, mask, predicted_um, insert)
        reason = RejectReason.no_overlap if result is None else result.reason
        if (
            reason in (RejectReason.weak_peak, RejectReason.no_overlap)
            and previous_image is not None
            and previous_rejected
        ):
            # Matching nothing near the prediction nor anywhere in the reference, or nothing left to match, after a
            # frame that was rejected too: is there texture at all? The frame just before overlaps this one almost
            # wholly (8 um apart at 1 mm/s); if even it does not match, or only through the bundle's pattern, the
            # tissue has no detail above the noise or the pattern at the probe's scale. (After an accepted frame, a
            # frame that matches nothing is more likely a bad one, displaced or corrupted, than the tissue's sudden
            # lack of texture.)
            if registrar.register(previous_image, image, mask, None).reason in self._NO_TEXTURE_EVIDENCE:
                reason = RejectReason.no_texture
        if result is None or not result.accepted:
            return self._reject(frame, predicted_um, reason, None if result is None else result.quality)

        via_keyframe = reference is self._keyframe
        shift_um = np.asarray(result.shift_px) * self.um_per_px
        measured = reference_um + shift_um
        step_um = measured - self._measured_um
        if since_s > 0.0:
            unexplained_um_s = (step_um - self._commanded_since_um) / since_s
            self._unexplained_um_s += self.UNEXPLAINED_GAIN * (unexplained_um_s - self._unexplained_um_s)
        self._last_accepted_t_s = frame.t_acq_s
        self._commanded_since_um = np.zeros(2)
        self._measured_um = measured
        self._position_um = measured.copy()
        self._end_rejection_run()
        if insert:
            self._pending_insert = (image, mask, (float(measured[0]), float(measured[1])), frame.seq)
        self._last_image = image
        # A new keyframe once the probe is keyframe_shift_px away, or would be after one more step like the last.
        ahead_um = float(np.hypot(*(measured - self._key_position_um))) + float(np.hypot(*step_um))
        if ahead_um >= self.config.keyframe_shift_px * self.um_per_px:
            self._keyframe = image
            self._key_position_um = measured.copy()
            if self._global is not None:
                covariance = self._chain_covariance_px2(reference, result.quality, via_keyframe)
                self._correct(self._global.keyframe(image, measured, covariance, self._canvas(insert)))
        self._record(frame.seq)
        return FrameEstimate(
            frame.seq,
            frame.t_acq_s,
            self.position_um,
            (float(shift_um[0]), float(shift_um[1])),
            result.quality,
            True,
            None,
            False,
            False,
        )

    def _travelled_beyond_reach(self, since_s: float) -> bool:
        """Whether, at its recent speed, the probe has gone beyond the last accepted frame's reach since it was taken:
        a whole-frame search against it could then only find a look-alike (a repetitive texture's next crypt or
        brick), never the frame's own tissue. The prediction stops extrapolating after max_extrapolation_s; the
        distance travelled does not."""
        travelled_um = float(np.hypot(*self._commanded_since_um)) + float(np.hypot(*self._unexplained_um_s)) * since_s
        return travelled_um > self._reach_um()

    def _reach_um(self) -> float:
        return (self._pipeline.working_px - self.config.template_px) / 2.0 * self.um_per_px

    def _beyond_reach(self, predicted_um: np.ndarray) -> bool:
        """Whether the predicted position is too far from the last accepted frame for a whole-frame registration."""
        return float(np.hypot(*(predicted_um - self._measured_um))) > self._reach_um()

    def _recorrect_references(self, regain: np.ndarray) -> None:
        """Bring the frames registered against, and the level at which a frame's pixel counts as saturated, to the
        fixed-pattern correction now applied to new frames (a corrected pixel near full scale is multiplied too)."""
        registrar = self._registrar
        if registrar is not None and isinstance(registrar.saturation_level, np.ndarray):
            mask = self._pipeline.mask
            registrar.saturation_level = np.where(
                mask, registrar.saturation_level * regain, registrar.saturation_level
            ).astype(np.float32)
        if self._keyframe is not None:
            self._keyframe = self._keyframe * regain
        if self._last_image is not None:
            self._last_image = self._last_image * regain
        if self._previous_image is not None:
            self._previous_image = self._previous_image * regain

    def _pattern_lock(self, relocated_um: np.ndarray, predicted_um: np.ndarray) -> bool:
        """Whether a relocalisation landed where the last accepted frame lies though the probe was predicted away
        from it: the bundle's fixed pattern in the mosaic matching the same pattern in the frame."""
        radius_um = self._registrar_radius_px() * self.um_per_px
        at_last = float(np.hypot(*(relocated_um - self._measured_um))) <= radius_um
        moved = float(np.hypot(*(predicted_um - self._measured_um))) > self.config.command_tolerance_px * self.um_per_px
        return at_last and moved

    def _registrar_radius_px(self) -> float:
        return 1.0 if self._registrar is None else self._registrar.fixed_pattern_radius_px

    def _relocalise(self, image: np.ndarray, predicted_um: np.ndarray) -> tuple[np.ndarray, float] | None:
        """Find the frame in the mosaic around the prediction: after a gap (dropped frames, a stall) the last frames
        no longer overlap the new one, but the mosaic of the scan does. Returns (frame centre um, NCC) or None."""
        if self.mosaic.bounds_um() is None:
            return None
        t = self.config.template_px
        side = image.shape[0]
        t0 = (side - t) // 2
        template = np.ascontiguousarray(image[t0 : t0 + t, t0 : t0 + t])
        if float(template.std()) <= 0.0:
            return None
        # The template's centre sits (t0 + (t - 1) / 2) - (side - 1) / 2 px from the frame's centre.
        centre_offset_px = t0 + (t - 1) / 2.0 - (side - 1) / 2.0
        reach_um = (t / 2.0 + self.config.relocalise_radius_px) * self.um_per_px
        px, py = predicted_um + centre_offset_px * self.um_per_px
        region, origin_um, _ = self.mosaic.render((px - reach_um, py - reach_um, px + reach_um, py + reach_um))
        valid = np.isfinite(region)
        if valid.mean() < self.RELOCALISE_MIN_COVERAGE:
            return None
        filled = np.where(valid, region, float(np.nanmean(region))).astype(np.float32)
        located = locate_template(template, filled)
        if located is None or located[1] < self.config.min_quality:
            return None
        (x, y), quality = located
        centre = np.array(
            [
                origin_um[0] + (x + (t - 1) / 2.0 - centre_offset_px) * self.um_per_px,
                origin_um[1] + (y + (t - 1) / 2.0 - centre_offset_px) * self.um_per_px,
            ]
        )
        return centre, quality

    def _accept_relocated(
        self, frame: Frame, image: np.ndarray, mask: np.ndarray, relocated: tuple[np.ndarray, float], insert: bool
    ) -> FrameEstimate:
        measured, quality = relocated
        log.info("frame %d relocated on the mosaic after %d rejected frames", frame.seq, self._consecutive_rejects)
        self._keyframe = image
        self._last_image = image
        self._key_position_um = measured.copy()
        self._measured_um = measured.copy()
        self._position_um = measured.copy()
        self._commanded_since_um = np.zeros(2)
        self._last_accepted_t_s = frame.t_acq_s
        self._end_rejection_run()
        if insert:
            self._pending_insert = (image, mask, self.position_um, frame.seq)
        if self._global is not None:
            sigma_um = self.config.global_positioning.relocalised_sigma_um
            self._global.anchor(image, measured, self._canvas(insert), sigma_um)
        self._record(frame.seq)
        return FrameEstimate(frame.seq, frame.t_acq_s, self.position_um, None, quality, True, None, False, False)

    def _anchor(
        self,
        registrar: Registrar,
        frame: Frame,
        image: np.ndarray,
        mask: np.ndarray,
        bridged_um: np.ndarray,
        insert: bool,
    ) -> FrameEstimate:
        """Start (or restart after a lost track) from this frame if it is usable, at the bridged position."""
        reason = registrar.check_frame(image, mask)
        if reason is not None:
            return self._reject(frame, bridged_um, reason, None)
        restarted = self._keyframe is not None
        if restarted:
            log.warning(
                "registration track re-anchored at frame %d after %d rejected frames",
                frame.seq,
                self._consecutive_rejects,
            )
        self._keyframe = image
        self._last_image = image
        self._key_position_um = bridged_um.copy()
        self._measured_um = bridged_um.copy()
        self._position_um = bridged_um.copy()
        self._commanded_since_um = np.zeros(2)
        self._unexplained_um_s = np.zeros(2)
        self._last_accepted_t_s = frame.t_acq_s
        self._end_rejection_run()
        if insert:
            self._pending_insert = (image, mask, self.position_um, frame.seq)
        if self._global is not None:
            sigma_um = self.config.global_positioning.bridge_sigma_um if restarted else None
            self._global.anchor(image, bridged_um, self._canvas(insert), sigma_um)
        self._record(frame.seq)
        return FrameEstimate(
            frame.seq, frame.t_acq_s, self.position_um, None, None, True, None, False, False, anchored=True
        )

    def _reject(
        self, frame: Frame, bridged_um: np.ndarray, reason: RejectReason | None, quality: float | None
    ) -> FrameEstimate:
        self.rejected += 1
        self._consecutive_rejects += 1
        if reason in self._TISSUE_CAUSES:
            self._run_cause = self._run_cause or reason
        elif reason is RejectReason.no_overlap and self._run_cause is not None:
            # Nothing left to register against because the run began on tissue the camera cannot follow: that, not
            # the overlap, is what the surgeon needs to read.
            reason = self._run_cause
        self._position_um = bridged_um.copy()
        self._record(frame.seq)
        return FrameEstimate(
            frame.seq, frame.t_acq_s, self.position_um, None, quality, False, reason, True, self.tracking_lost
        )

    def _end_rejection_run(self) -> None:
        self._consecutive_rejects = 0
        self._run_cause = None

    # ------------------------------------------------------------------------------------------ global positioning

    def _canvas(self, insert: bool) -> int | None:
        """The number of the mosaic a frame goes into (None when it only tracks the probe)."""
        return self._canvas_count - 1 if insert else None

    def _record(self, seq: int) -> None:
        if self._global is not None:
            self._global.record(seq, self._position_um)

    def _correct(self, correction_um: np.ndarray) -> None:
        """Move the live track by the incremental solve's correction of the current keyframe."""
        self._key_position_um = self._key_position_um + correction_um
        self._measured_um = self._measured_um + correction_um
        self._position_um = self._position_um + correction_um
        if self._pending_insert is not None:
            image, mask, (x_um, y_um), seq = self._pending_insert
            self._pending_insert = (image, mask, (x_um + correction_um[0], y_um + correction_um[1]), seq)

    def _chain_covariance_px2(self, reference: np.ndarray, quality: float | None, via_keyframe: bool) -> np.ndarray:
        """Covariance of the new keyframe's offset from the current one: the registration's (from its template and
        peak); twice that when it was measured from the last frame rather than the keyframe (two registrations)."""
        t = self.config.template_px
        t0 = (reference.shape[0] - t) // 2
        covariance = shift_covariance_px2(
            reference[t0 : t0 + t, t0 : t0 + t], quality or 0.0, self.config.global_positioning.shift_floor_px
        )
        return covariance if via_keyframe else 2.0 * covariance

    def refine(self) -> SolveReport | None:
        """Solve the whole track's pose graph (at the end of a scan); None when global positioning is off."""
        return None if self._global is None else self._global.refine()

    def refined_positions_um(self) -> dict[int, tuple[float, float]]:
        """Each frame's position after refine() (seq -> x, y um); empty when global positioning is off."""
        return {} if self._global is None else self._global.refined_positions_um()

    def keyframe_mosaic(
        self, which: KeyframePositions = KeyframePositions.refined, of: Mosaic | None = None
    ) -> Mosaic | None:
        """The keyframes composed at positions `which`: those inserted into the mosaic `of` (one this track filled,
        e.g. a scan's), or into any; None when global positioning is off or there is no such keyframe.

        The refined positions need the whole graph solved first (refine()), so this costs a full solve plus one
        insertion per keyframe: call it off the acquisition path, at the end of a scan.
        """
        if self._global is None:
            return None
        canvas = None
        if of is not None:
            canvas = self._canvases.get(of)
            if canvas is None:
                return None
        if which is KeyframePositions.refined:
            self._global.refine()
        return self._global.compose(which, self.config.tile_px, self.config.insert_mode, canvas)

    @property
    def global_positioning(self) -> GlobalPositioning | None:
        return self._global
