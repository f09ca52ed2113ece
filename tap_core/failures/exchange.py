"""Moving labels and videos in and out of a LabelStore.

Export: JSON (every episode with each annotator's latest label, the adjudicated label and the
full label history, so an import is lossless) and CSV (one row per episode with the latest
label of each annotator and the adjudicated label). Import: either file from another annotator,
merged without duplicates (episodes matched by uid, else by their identifying fields; labels by
uid). Video import: a folder of MP4s (a real robot's, say) with an optional metadata CSV; files
that are corrupt, empty or not video are listed with the reason and skipped."""

from __future__ import annotations

# moved to label_export, label_import, label_checks, video_import and lerobot_queue; imported
# here for callers
from tap_core.failures.label_checks import MAX_DEPTH, check_media_path  # noqa: F401
from tap_core.failures.label_export import (  # noqa: F401
    EPISODE_EXPORT,
    FORMAT,
    FORMULA_STARTS,
    LABEL_EXPORT,
    LABEL_FIELDS_CSV,
    SPECIAL,
    export_csv,
    export_json,
    export_records,
    neutralise,
    restore_cell,
)
from tap_core.failures.label_import import (  # noqa: F401
    MATCH_FIELDS,
    MergeReport,
    import_labels,
    parse_labels,
)
from tap_core.failures.lerobot_queue import queue_episodes, queue_summary  # noqa: F401
from tap_core.failures.video_import import (  # noqa: F401
    VIDEO_SUFFIXES,
    VideoImportReport,
    import_videos,
    probe_video,
)
