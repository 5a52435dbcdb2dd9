"""A drive's labels with a person's corrections over the machine's (see
:mod:`mapping.review.corrections` for what a correction is, :mod:`mapping.review.cars` for what
decides a corrected car's box).

Usage::

    review = Review(landmark_map, corrections)        # in the order they were made
    labels = review.labels(12)                        # each label's extra["origin"]: machine,
                                                      # human or interpolated
    review.attachments["c000004"]                     # (car id, "attached" | "reattached" |
                                                      #  "unattached")

Semantics:

* No correction, no change: a frame no correction reaches has exactly the machine's labels.
* A correction names a car by the id its labels carry (``track_id``). Where the map no longer
  has that landmark (a re-run renumbered them; the map merged it into another), the correction
  re-attaches to the machine landmark nearest its anchor in the world (within a gate of
  :data:`REATTACH_GATE` car lengths, at least 2 m), or is listed as unattached and not applied.
* A car a person placed (a pin, keyframes, or one confirmed parked) is labelled in every frame
  where its box is in view: in front of the camera, within the map's range, truncated at most
  ``labels.max_truncated``, not wholly covered by nearer cars (``labels.hide_coverage`` is the
  machine's doubt of its own labels; a person's box is not doubted: its ``occluded`` says how
  hidden it is). Machine
  labels that duplicate it (IoU ≥ ``labels.nms_iou``) give way, and so do those of a new
  landmark where a person deleted a parked car (unless the map takes it for moving, or a
  correction names it): a deleted car is not resurrected, and a car passing is not hidden.
* A trimmed car is labelled only in the frames a person gave it (a box set later in a frame
  outside them extends them to it); a hidden one not in the frames a person hid it in.
* In a frame a correction reaches, occlusion is computed afresh over all its labels (and the
  truncation of the corrected ones); elsewhere the machine's fields stand.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from mapping.contracts.detections import Detection
from mapping.geometry.boxes import box_to_world, float3, iou_2d
from mapping.landmark_map import LandmarkMap, fusion_settings
from mapping.map import estimate as est
from mapping.review import placing
from mapping.review.cars import Car, Part
from mapping.review.corrections import Correction, CorrectionError, WorldBox

__all__ = ["ATTACHED", "REATTACHED", "REATTACH_GATE", "UNATTACHED", "Review"]

ATTACHED, REATTACHED, UNATTACHED = "attached", "reattached", "unattached"
REATTACH_GATE = 0.6  # car lengths

# Deleted parked cars keep machine labels off their box above this IoU.
_DELETED_IOU = 0.5


class Review:
    """The corrected labels of one map (see the module docstring).

    Args:
        landmark_map: the machine's map.
        corrections: the live corrections, in the order they were made.
        machine_labels: optional cache (frame → the map's labels) shared between reviews of
            one map revision.
    """

    def __init__(
        self,
        landmark_map: LandmarkMap,
        corrections: Sequence[Correction] = (),
        machine_labels: dict[int, list[Detection]] | None = None,
    ):
        self.map = landmark_map
        self.corrections = list(corrections)
        self.cars: dict[int, Car] = {}
        self.attachments: dict[str, tuple[int | None, str]] = {}
        self.reviewed: list[tuple[int, int]] = []
        self._owner: dict[int, int] = {}  # machine landmark → the car that took it (merge)
        self._deleted_boxes: list[WorldBox] = []
        self._touched: dict[str, set[int]] = {}  # correction → the cars it changed
        self._machine = {} if machine_labels is None else machine_labels
        for c in self.corrections:
            self._apply(c)
        self.reviewed = _union(self.reviewed)
        self._cars_of: dict[int, list[Car]] = {}  # machine landmark → the cars made of it
        for car in self.cars.values():
            for part in car.parts:
                self._cars_of.setdefault(part.landmark, []).append(car)
        self._fused = {car.id: self._fused_box(car) for car in self.cars.values()}

    # ------------------------------------------------------------------ reading

    def machine_labels(self, frame: int) -> list[Detection]:
        if frame not in self._machine:
            self._machine[frame] = self.map.labels_for_frame(frame)
        return self._machine[frame]

    def pose(self, frame: int) -> np.ndarray:
        """The frame's pose; raises CorrectionError (field ``frame``) for a frame not added."""
        record = self.map.state.frames.get(frame)
        if record is None:
            raise CorrectionError(f"frame {frame} has not been added to the session", "frame")
        return record.T_world_cam

    def knows(self, car: int) -> bool:
        """Whether ``car`` is a car of this review (a machine landmark or a person's car)."""
        car = self._owner.get(car, car)
        if car in self.cars:
            return not self.cars[car].deleted
        return car in self.map.state.landmarks

    def resolve(self, car: int) -> int:
        """The car ``car`` stands for now (a car merged into another stands for that one)."""
        return self._owner.get(car, car)

    def conflict(self, cars: Sequence[int], seen: int) -> Correction | None:
        """The latest correction committed after revision ``seen`` that changed one of
        ``cars`` (ids as the reviewer saw them), or None."""
        wanted = {self.resolve(x) for x in cars}
        for c in reversed(self.corrections):
            if c.committed <= seen:
                break
            if {self.resolve(x) for x in self._touched.get(c.id, ())} & wanted:
                return c
        return None

    def anchor(self, car: int, frame: int | None = None) -> tuple[int, WorldBox] | None:
        """(frame, world box) of ``car`` to anchor a correction of it: in ``frame``, or else
        in the middle of its observed frames (None: nothing places it)."""
        car = self.resolve(car)
        if frame is None:
            c = self.cars.get(car)
            frames: list[int] = []
            if c is not None:
                frames = sorted(c.keyframes) + ([c.pin_frame] if c.pin_frame is not None else [])
                ids = [p.landmark for p in c.parts]
            else:
                ids = [car]
            for lid in ids:
                lm = self.map.state.landmarks.get(lid)
                if lm is not None and lm.n_obs:
                    seen = lm.observed_frames
                    frames.append(int(seen[len(seen) // 2]))
            frames = [f for f in frames if f in self.map.state.frames]
            if not frames:
                return None
            frame = frames[0]
        box = self.box_of(car, frame)
        return None if box is None else (frame, box)

    def box_of(self, car: int, frame: int) -> WorldBox | None:
        """The car's world box in ``frame`` as its label there shows it, or else its fused or
        placed box (None: nothing places it)."""
        car = self.resolve(car)
        for label in self.labels(frame):
            if label.track_id == car:
                return _label_world_box(label, self.pose(frame))
        c = self.cars.get(car)
        if c is not None:
            placed = c.world_box(frame)
            if placed is not None:
                return placed[0]
            if c.refit is not None:
                return c.refit
        lm = self.map.state.landmarks.get(car)
        if lm is None and c is not None and c.parts:
            lm = self.map.state.landmarks.get(c.parts[0].landmark)
        if lm is None:
            return None
        return WorldBox(lm.location.copy(), lm.R.copy(), lm.dims.copy())

    def labels(self, frame: int) -> list[Detection]:
        """The frame's labels, nearest first; each one's ``extra`` says its ``origin`` and the
        ``corrections`` behind it."""
        machine = self.machine_labels(frame)
        if not self.cars and not self._deleted_boxes:
            return machine
        T = self.pose(frame)
        placed: list[tuple[Car, WorldBox, str]] = []
        for car in self.cars.values():
            if car.deleted:
                continue
            box = car.world_box(frame)
            if box is None and car.motion == "parked":
                fused = car.refit or self._fused[car.id]
                box = None if fused is None or not car.holds(frame) else (fused, "machine")
            if box is not None:
                placed.append((car, *box))
        labels = placing.placed_labels(self.map, T, placed)
        taken = {d.track_id for d in labels}
        best: dict[int, Detection] = {}
        touched = bool(labels)
        for d in machine:
            assert d.track_id is not None
            car_id = self._car_of(d.track_id, frame)
            if car_id is None or car_id in taken:
                touched = touched or car_id is None
                continue
            corrected = self.cars.get(car_id)
            if corrected is not None:
                touched = True
                changed = self._machine_label(d, corrected, T)
                if changed is None:
                    continue
                d = changed
            if car_id not in best or (d.score or 0) > (best[car_id].score or 0):
                best[car_id] = d
        rest = self._not_duplicates(list(best.values()), labels, T)
        touched = touched or len(rest) < len(best)
        if not touched:
            return machine
        return placing.finish(self.map.config, labels + rest)

    def cars_json(self) -> list[dict[str, Any]]:
        """Every car of the review in the world (the machine's landmarks, corrected), for a
        bird's-eye view: id, origin, motion, box, frames, corrections."""
        out = []
        for lid in sorted(self.map.state.landmarks):
            car_id = self._owner.get(lid, lid)
            if car_id != lid or lid in self.cars:
                continue
            lm = self.map.state.landmarks[lid]
            out.append(_car_json(lid, "machine", _motion(lm.status), WorldBox(lm.location, lm.R,
                                 lm.dims), [int(f) for f in _span(lm.observed_frames)], []))  # fmt: skip
        for car in self.cars.values():
            if car.deleted:
                continue
            frame = min(car.keyframes) if car.keyframes else None
            placed = car.world_box(frame) if frame is not None else None
            box = car.pin or (placed[0] if placed else None) or car.refit or self._fused_box(car)
            if box is None:
                continue
            origin = "human" if (car.pin is not None or car.keyframes) else "machine"
            motion = car.motion or self._machine_motion(car)
            out.append(_car_json(car.id, origin, motion, box, self._frames_of(car),
                                 car.corrections))  # fmt: skip
        return sorted(out, key=lambda c: c["id"])

    # ------------------------------------------------------------------ applying

    def _apply(self, c: Correction) -> None:
        if c.op == "mark_reviewed":
            first, last = c.fields["frames"]
            self.reviewed.append((first, last))
            self.attachments[c.id] = (None, ATTACHED)
            return
        if c.op == "add":
            self._add(c)
            self._touched[c.id] = {self.attachments[c.id][0] or 0}
            return
        names = c.fields["landmarks"] if c.op == "merge" else [c.fields["landmark"]]
        anchors = list(c.anchors) + [None] * (len(names) - len(c.anchors))
        cars = [self._attach(int(n), c, a) for n, a in zip(names, anchors, strict=True)]
        if any(x is None for x in cars) or (c.op == "merge" and cars[0] == cars[1]):
            self.attachments[c.id] = (None, UNATTACHED)
            return
        self._touched[c.id] = {x for x in cars if x is not None} | (
            {c.landmark} if c.op == "split" and c.landmark is not None else set()
        )
        car = self._car(cars[0])  # type: ignore[arg-type]
        car.corrections.append(c.id)
        if c.op == "set_box":
            self._set_box(car, c)
        elif c.op == "delete":
            car.deleted = True
            fused = self._fused_box(car)
            if fused is not None and (car.motion or self._machine_motion(car)) == "parked":
                self._deleted_boxes.append(car.pin or fused)
        elif c.op == "set_motion":
            car.motion = c.fields["motion"]
        elif c.op == "trim":
            car.span = (int(c.fields["frames"][0]), int(c.fields["frames"][1]))
        elif c.op == "hide":
            car.hidden.append((int(c.fields["frames"][0]), int(c.fields["frames"][1])))
        elif c.op == "merge":
            self._merge(car, self._car(cars[1]))  # type: ignore[arg-type]
        elif c.op == "split":
            self._split(car, c)

    def _attach(self, name: int, c: Correction, anchor: tuple[int, WorldBox] | None) -> int | None:
        """The car ``name`` stands for (recording how it attached: the worst of its names),
        or None."""
        name = self.resolve(name)
        status = ATTACHED
        if not (
            name in self.cars or (name in self.map.state.landmarks and self._near(name, anchor))
        ):
            found = self._nearest(anchor)
            name, status = (found, REATTACHED) if found is not None else (-1, UNATTACHED)
        before = self.attachments.get(c.id, (None, ATTACHED))[1]
        if before != ATTACHED:
            status = UNATTACHED if UNATTACHED in (before, status) else REATTACHED
        if c.id not in self.attachments or status != ATTACHED:
            self.attachments[c.id] = (None if name < 0 else name, status)
        return None if name < 0 else name

    def _near(self, lid: int, anchor: tuple[int, WorldBox] | None) -> bool:
        """Whether machine landmark ``lid`` is still the car of ``anchor`` (a re-run reuses
        ids for other cars): within the gate of it at the anchor's frame."""
        if anchor is None:
            return True
        frame, box = anchor
        where = None
        if frame in self.map.state.frames:
            for d in self.machine_labels(frame):
                if d.track_id == lid:
                    where = _label_world_box(d, self.pose(frame)).location
        lm = self.map.state.landmarks[lid]
        if where is None and lm.status == "moving":
            return True  # nowhere to compare it at that frame: its id stands
        where = lm.location if where is None else where
        return bool(np.linalg.norm(where - box.location) <= _gate(box))

    def _nearest(self, anchor: tuple[int, WorldBox] | None) -> int | None:
        """The machine landmark nearest the anchor in the world, within the gate."""
        if anchor is None:
            return None
        frame, box = anchor
        gate = _gate(box)
        candidates: list[tuple[float, int]] = []
        if frame in self.map.state.frames:
            T = self.pose(frame)
            for d in self.machine_labels(frame):
                where = _label_world_box(d, T).location
                candidates.append(
                    (float(np.linalg.norm(where - box.location)), int(d.track_id or 0))
                )
        for lid, lm in self.map.state.landmarks.items():
            if lm.status != "moving":
                candidates.append((float(np.linalg.norm(lm.location - box.location)), lid))
        inside = sorted(c for c in candidates if c[0] <= gate)
        for _, lid in inside:
            car = self.resolve(lid)
            if car not in self.cars or not self.cars[car].deleted:
                return car
        return None

    def _car(self, car_id: int) -> Car:
        if car_id not in self.cars:
            self.cars[car_id] = Car(car_id, parts=[Part(car_id)])
        return self.cars[car_id]

    def _add(self, c: Correction) -> None:
        assert c.landmark is not None and c.box is not None
        box = c.box.to_world(self.pose(c.fields["frame"]))
        car = Car(c.landmark, human=True, motion=c.fields.get("motion", "parked"))
        if car.motion == "moving":
            car.keyframes[c.fields["frame"]] = box
        else:
            car.pin, car.pin_frame = box, c.fields["frame"]
        car.corrections.append(c.id)
        self.cars[car.id] = car
        self.attachments[c.id] = (car.id, ATTACHED)

    def _set_box(self, car: Car, c: Correction) -> None:
        assert c.box is not None
        frame = c.fields["frame"]
        box = c.box.to_world(self.pose(frame))
        car.dims = box.dims
        if car.span is not None:  # a person's box says the car is there in that frame
            car.span = (min(car.span[0], frame), max(car.span[1], frame))
        if (car.motion or self._machine_motion(car)) == "moving":
            car.keyframes[frame] = box
        else:
            car.pin, car.pin_frame = box, frame

    def _merge(self, keep: Car, gone: Car) -> None:
        keep.parts += gone.parts
        for part in gone.parts:
            self._owner[part.landmark] = keep.id
        self._owner[gone.id] = keep.id
        for k, box in gone.keyframes.items():
            keep.keyframes.setdefault(k, box)
        keep.pin = keep.pin or gone.pin
        keep.dims = keep.dims if keep.dims is not None else gone.dims
        keep.corrections += [x for x in gone.corrections if x not in keep.corrections]
        keep.first, keep.last = min(keep.first, gone.first), max(keep.last, gone.last)
        keep.hidden += gone.hidden
        if keep.span is None or gone.span is None:
            keep.span = None
        else:
            keep.span = (min(keep.span[0], gone.span[0]), max(keep.span[1], gone.span[1]))
        del self.cars[gone.id]

    def _split(self, car: Car, c: Correction) -> None:
        assert c.landmark is not None
        at = c.fields["frame"]
        later = Car(c.landmark, human=True, motion=car.motion, dims=car.dims,
                    first=max(at, car.first), last=car.last, span=car.span,
                    hidden=list(car.hidden))  # fmt: skip
        later.corrections = [c.id]
        car.last = min(car.last, at - 1)
        for part in list(car.parts):
            if part.last >= at:
                later.parts.append(Part(part.landmark, max(part.first, at), part.last))
                part.last = at - 1
        car.parts = [p for p in car.parts if p.first <= p.last]
        later.keyframes = {k: b for k, b in car.keyframes.items() if k >= at}
        car.keyframes = {k: b for k, b in car.keyframes.items() if k < at}
        if car.pin is not None and car.pin_frame is not None and car.pin_frame >= at:
            later.pin, later.pin_frame, car.pin, car.pin_frame = car.pin, car.pin_frame, None, None
        if (car.motion or self._machine_motion(car)) == "parked":
            car.refit, later.refit = self._refit(car), self._refit(later)
        self.cars[later.id] = later
        self.attachments[c.id] = (car.id, self.attachments[c.id][1])

    # ------------------------------------------------------------------ machine side

    def _car_of(self, lid: int, frame: int) -> int | None:
        """The car machine landmark ``lid``'s label of ``frame`` belongs to (None: to none)."""
        owner = self._owner.get(lid, lid)
        if owner not in self.cars:
            return owner
        for c in self._cars_of.get(lid, ()):
            if any(p.landmark == lid and p.holds(frame) for p in c.parts):
                return None if c.deleted or not c.holds(frame) else c.id
        return None

    def _machine_motion(self, car: Car) -> str:
        for part in car.parts:
            lm = self.map.state.landmarks.get(part.landmark)
            if lm is not None:
                return _motion(lm.status)
        return "parked"

    def _fused_box(self, car: Car) -> WorldBox | None:
        for part in car.parts:
            lm = self.map.state.landmarks.get(part.landmark)
            if lm is not None:
                dims = lm.dims if car.dims is None else car.dims
                return WorldBox(lm.location.copy(), lm.R.copy(), np.array(dims))
        return car.pin

    def _refit(self, car: Car) -> WorldBox | None:
        """The car's box fused from its own parts' observations (None: none)."""
        settings = fusion_settings(self.map.config)
        obs, weights = [], []
        for part in car.parts:
            lm = self.map.state.landmarks.get(part.landmark)
            if lm is None:
                continue
            frames = lm.obs[:, 0]
            mask = (frames >= part.first) & (frames <= part.last)
            obs.append(lm.obs[mask])
            weights.append(lm.cached_weights(settings.noise, mask))
        if not obs or sum(len(o) for o in obs) == 0:
            return None
        rows = np.concatenate(obs)
        w = type(weights[0])(*(np.concatenate(x) for x in zip(*weights, strict=True)))
        e = est.fuse(rows, w, settings)
        return WorldBox(e.location, e.R, e.dims)

    def _frames_of(self, car: Car) -> list[int]:
        """(first, last) frame the car is labelled in, about: its keyframes, its landmarks'
        observed frames, and where its pin is in view."""
        frames: list[float] = list(car.keyframes)
        if car.pin is not None and car.motion != "moving":
            frames += placing.in_view(self.map, car.pin)
        for part in car.parts:
            lm = self.map.state.landmarks.get(part.landmark)
            if lm is not None and lm.n_obs:
                seen = lm.observed_frames
                seen = seen[(seen >= part.first) & (seen <= part.last)]
                frames += [float(seen.min()), float(seen.max())] if len(seen) else []
        if not frames:
            return []
        first, last = min(frames), max(frames)
        if car.span is not None:
            first, last = max(first, car.span[0]), min(last, car.span[1])
        return [int(first), int(last)] if first <= last else []

    def _machine_label(self, d: Detection, car: Car, T: np.ndarray) -> Detection | None:
        """A machine label of a corrected car: its refit box or its person's size (None: that
        box is out of view)."""
        extra = {**d.extra, "origin": "machine", "corrections": list(car.corrections),
                 "landmark_id": car.id}  # fmt: skip
        d = d.with_(track_id=car.id, extra=extra)
        if car.refit is None and car.dims is None:
            return d
        box = car.refit or _label_world_box(d, T)
        if car.dims is not None:
            box = WorldBox(box.location, box.R, car.dims)
        placed = placing.project(self.map, T, [box])
        if placed is None or placed[2][0] is None:
            return None
        return d.with_(dims=float3(box.dims), location=placed[0][0], rotation_y=placed[1][0],
                       bbox=placed[2][0], truncated=float(placed[3][0]))  # fmt: skip

    def _not_duplicates(
        self, machine: list[Detection], placed: list[Detection], T: np.ndarray
    ) -> list[Detection]:
        """The machine labels that neither duplicate a placed car nor sit on a deleted one
        (a parked car a person deleted keeps off the labels of other landmarks the map does
        not take for moving, and no one corrected: a false car come back, not a car
        passing)."""
        if not machine:
            return machine
        walls = [d.bbox for d in placed]
        projected = placing.project(self.map, T, self._deleted_boxes)
        deleted = [] if projected is None else [b for b in projected[2] if b is not None]
        if not walls and not deleted:
            return machine
        boxes = np.array([d.bbox for d in machine], dtype=np.float64)
        keep = np.ones(len(machine), dtype=bool)
        if walls:
            iou = iou_2d(boxes, np.array(walls, dtype=np.float64))
            keep &= ~(iou >= self.map.config.labels.nms_iou).any(axis=1)
        if deleted:
            iou = iou_2d(boxes, np.array(deleted, dtype=np.float64))
            parked = np.array([self._parked_machine(d.track_id) for d in machine])
            keep &= ~((iou >= _DELETED_IOU).any(axis=1) & parked)
        return [d for d, k in zip(machine, keep, strict=True) if k]

    def _parked_machine(self, lid: int | None) -> bool:
        """Whether ``lid`` is a machine landmark no one corrected that is not moving."""
        if lid is None or lid in self.cars:
            return False
        lm = self.map.state.landmarks.get(lid)
        return lm is not None and lm.status != "moving"


def _label_world_box(d: Detection, T_world_cam: np.ndarray) -> WorldBox:
    loc, R = box_to_world(T_world_cam, np.array([d.location]), np.array([d.rotation_y]))
    return WorldBox(np.asarray(loc[0]), np.asarray(R[0]), np.array(d.dims, dtype=np.float64))


def _gate(box: WorldBox) -> float:
    return max(2.0, REATTACH_GATE * float(box.dims[2]))


def _motion(status: str) -> str:
    return "moving" if status == "moving" else "parked"


def _span(frames: np.ndarray) -> list[float]:
    return [float(frames[0]), float(frames[-1])] if len(frames) else []


def _car_json(car_id: int, origin: str, motion: str, box: WorldBox, frames: list[int],
              corrections: list[str]) -> dict[str, Any]:  # fmt: skip
    yaw = math.atan2(-box.R[2, 0], box.R[0, 0])
    return {"id": int(car_id), "origin": origin, "motion": motion,
            "location_world": box.location.tolist(), "R_world_obj": box.R.ravel().tolist(),
            "yaw_world": yaw, "dims": [float(x) for x in box.dims], "frames": frames,
            "corrections": list(corrections)}  # fmt: skip


def _union(ranges: list[tuple[int, int]]) -> list[tuple[int, int]]:
    out: list[tuple[int, int]] = []
    for a, b in sorted(ranges):
        if out and a <= out[-1][1] + 1:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        else:
            out.append((a, b))
    return out
