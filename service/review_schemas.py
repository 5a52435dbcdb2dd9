"""The review's wire forms: a correction in (one model per op, told apart by ``op``), a
correction out, the corrected labels of many frames, and the review page's bundle."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field

from service.schemas import CameraOut, LabelOut, _In, _json_safe

__all__ = [
    "AllLabelsOut",
    "CorrectionIn",
    "CorrectionList",
    "CorrectionOut",
    "FrameLabels",
    "ReviewOut",
    "UndoOut",
]

Id = Annotated[int, Field(ge=0, le=2**62)]
Motion = Literal["parked", "moving"]
FrameRange = Annotated[list[Id], Field(min_length=2, max_length=2, description="first, last")]


class BoxIn(_In):
    """A KITTI 3D box in the camera of the correction's ``frame`` (as in the Detection wire
    form)."""

    dims: list[Annotated[float, Field(gt=0.0, le=30.0)]] = Field(
        min_length=3, max_length=3, description="h, w, l metres."
    )
    location: list[Annotated[float, Field(ge=-1e4, le=1e4)]] = Field(
        min_length=3, max_length=3, description="x, y, z metres: the bottom centre, z > 0."
    )
    rotation_y: float = Field(ge=-10.0, le=10.0, description="Heading, radians.")


class _Correction(_In):
    revision: int = Field(ge=0, description="The session revision the reviewer saw.")
    reviewer: str = Field(min_length=1, max_length=100, description="Who makes it.")


class SetBoxIn(_Correction):
    """A parked car's world box in every frame; a moving car's keyframe."""

    op: Literal["set_box"]
    landmark: Id = Field(description="The car: a label's track_id.")
    frame: Id
    box: BoxIn


class AddIn(_Correction):
    """A car the map missed: a person's car from now on."""

    op: Literal["add"]
    frame: Id
    box: BoxIn
    motion: Motion = "parked"


class DeleteIn(_Correction):
    """No car: never labelled again."""

    op: Literal["delete"]
    landmark: Id


class MergeIn(_Correction):
    """One car the map split in two: the second's frames become the first's."""

    op: Literal["merge"]
    landmarks: list[Id] = Field(min_length=2, max_length=2)


class SplitIn(_Correction):
    """Two cars the map joined: a new car from ``frame`` on."""

    op: Literal["split"]
    landmark: Id
    frame: Id


class SetMotionIn(_Correction):
    """Parked (labelled wherever its box is in view) or moving, over the motion test."""

    op: Literal["set_motion"]
    landmark: Id
    motion: Motion


class TrimIn(_Correction):
    """The car is there only in these frames: no label of it outside them."""

    op: Literal["trim"]
    landmark: Id
    frames: FrameRange


class HideIn(_Correction):
    """The car is not labelled in these frames (not there, or not this car)."""

    op: Literal["hide"]
    landmark: Id
    frames: FrameRange


class MarkReviewedIn(_Correction):
    """A person checked these frames: their labels are complete."""

    op: Literal["mark_reviewed"]
    frames: FrameRange


CorrectionIn = Annotated[
    SetBoxIn
    | AddIn
    | DeleteIn
    | MergeIn
    | SplitIn
    | SetMotionIn
    | TrimIn
    | HideIn
    | MarkReviewedIn,
    Field(discriminator="op"),
]


class Attachment(BaseModel):
    landmark: int | None = Field(description="The car it applies to now (None: none).")
    status: Literal["attached", "reattached", "unattached"] = Field(
        description="reattached: its car was renumbered (a re-run) and found again by its "
        "world box; unattached: no car there any more, so it does not apply."
    )


class CorrectionOut(BaseModel):
    id: str
    seq: int
    op: str
    fields: dict[str, Any] = Field(description="The op's own fields, as taken.")
    reviewer: str
    revision: int = Field(description="The session revision after it.")
    seen: int = Field(description="The session revision its reviewer saw.")
    landmark: int | None = Field(description="The car it changed or made.")
    created: float
    attached: Attachment

    @classmethod
    def of(cls, stored: dict[str, Any]) -> CorrectionOut:
        return cls(
            id=stored["id"], seq=stored["seq"], op=stored["op"], fields=stored["fields"],
            reviewer=stored["reviewer"], revision=stored["committed"], seen=stored["revision"],
            landmark=stored["landmark"], created=stored["created"],
            attached=Attachment(**stored["attached"]),
        )  # fmt: skip


class CorrectionList(BaseModel):
    session_id: str
    revision: int
    corrections: list[CorrectionOut]
    unattached: list[str] = Field(description="Corrections whose car is gone (after a re-run).")


class UndoOut(BaseModel):
    id: str
    revision: int
    undone: bool


class FrameLabels(BaseModel):
    index: int
    labels: list[LabelOut]


class AllLabelsOut(BaseModel):
    session_id: str
    version: int = Field(description="The review revision (session version) they reflect.")
    revision: int = Field(description="The machine map's revision.")
    frames: list[FrameLabels]


class FramePose(BaseModel):
    index: int
    T_world_cam: list[float]
    has_image: bool


class ReviewOut(BaseModel):
    """Everything the review page draws besides the labels and images."""

    session_id: str
    version: int
    revision: int
    camera: CameraOut
    frames: list[FramePose]
    cars: list[dict[str, Any]] = Field(
        description="Every car in the world frame: id, origin, motion, location_world, "
        "R_world_obj, yaw_world, dims, frames (first, last), corrections."
    )
    reviewed: list[list[int]] = Field(description="Reviewed frame ranges (first, last).")
    corrections: list[CorrectionOut]

    @classmethod
    def safe_cars(cls, cars: list[dict[str, Any]]) -> list[dict[str, Any]]:
        return list(_json_safe(cars))
