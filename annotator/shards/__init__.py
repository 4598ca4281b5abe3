"""The shard build: every episode's frames, graph and CoT joined into Parquet shards plus ``meta/``.

```
S/data/shard-00000.parquet   one row per reference frame (schema ``shard``, zstd, row groups of
                             [shard] row_group_rows); episodes are never split across files
S/meta/info.json             schema version, fps, features, cameras, robot, pipeline, totals
S/meta/episodes.jsonl        one line per episode: index, source log, task, variant, length, rows, shard
S/meta/episodes_stats.jsonl  per-episode statistics of state and action
S/meta/stats.json            the merged statistics (mean, std, min, max, q01, q99, count)
S/meta/split.json            train / validation episodes (deterministic, by a hash of the episode id)
```
The whole folder is written under a hidden temporary sibling and renamed into place when complete,
so a crash (even SIGKILL) never leaves a folder that looks complete. docs/shards.md is the reference.

Modules: ``columns`` (column names, per-camera Arrow types, writer options: import the names from
there), ``plan`` (each camera's encodings, checked across episodes; the per-episode record),
``payloads`` (image and depth bytes from the ingest tables), ``rows`` (one episode's rows and action
chunks), ``stats`` (normalisation statistics), ``meta`` (the ``meta/`` files), ``builder``
(``ShardBuilder``, ``build_shards``: the entry points).
"""
