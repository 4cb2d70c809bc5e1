"""Recorded data in and out: ROS 1 bags, ROS 2 bags and MCAP ingested into the dataset format
(:mod:`pipeline.twin.dataset`), and datasets with their results exported as MCAP with
Foxglove's schemas. Names are imported on first use (:mod:`pipeline.lazy`).
"""

from pipeline.lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        "mcap_export": ["McapSummary", "dataset_frames", "write_mcap"],
        "mcap_inputs": ["CloudFrame", "ForceTrace", "LabelMark"],
        "params": ["McapParams"],
        "mcap_bench": ["McapBenchParams", "bench_dataset", "time_exports"],
        "bag": ["BagSummary", "list_topics", "open_bag"],
        "pointcloud2": ["DecodedCloud", "decode_pointcloud2"],
        "ingest": ["IngestParams", "ingest_bag"],
        "topics": ["IngestTopics"],
        "sync": ["RecordingWarning"],
        "writer": ["BagWriter"],
        "bench": ["IngestBenchParams", "ingest_bench"],
    },
)
