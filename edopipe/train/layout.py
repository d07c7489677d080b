"""The file names of a run folder, free of torch, so that the pipeline's train stage and its
progress bars name them without loading it (:mod:`edopipe.train.runs` reads and writes them)."""

RUN_CARD_NAME = "run.json"
METRICS_NAME = "metrics.jsonl"
LOG_NAME = "train.log"
BEST_CHECKPOINT = "best.pt"
LAST_CHECKPOINT = "last.pt"
