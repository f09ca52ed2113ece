"""Moving labels and videos in and out of a LabelStore: the old home of label_export (JSON and
CSV, lossless), label_import (merged without duplicates), label_checks (the one validator of
imported records), video_import (a folder of MP4s) and lerobot_queue (workbench episodes into
the failure queue). Their names stay importable from here until callers move."""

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
