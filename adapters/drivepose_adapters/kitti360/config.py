"""Options of the KITTI-360 adapter (the common adapter options plus the KITTI-360 ones).

No `from __future__ import annotations` here: the CLI's `--option value` coercion reads the real field types.
"""
from dataclasses import dataclass, field
from typing import ClassVar

from ..common import CommonOptions


@dataclass
class Config(CommonOptions):
    """KITTI-360: SOURCE is the dataset root, --scene the sequence (2013_05_28_drive_0000_sync, or 0000)."""

    adapter_name: ClassVar[str] = "kitti360"

    subsequence_first_frame: int = field(default=500, metadata={"help": (
        "KITTI-360 frame id where the first subsequence starts (the paper uses 500; lower it for short tests)")})
    boxes: str = field(default="auto", metadata={"help": (
        "folder of data_3d_bboxes/ to read {seq}.xml from: 'auto' (train_full/, then train/), a folder name, or "
        "'none'")})

    def __post_init__(self):
        super().__post_init__()
        from drivepose.errors import ConfigError

        if self.subsequence_first_frame < 0:
            raise ConfigError(f"subsequence_first_frame must be >= 0, got {self.subsequence_first_frame}",
                              "kitti360 config: subsequence_first_frame", "use a frame id >= 0, e.g. 0")
