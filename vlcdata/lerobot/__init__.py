"""LeRobot datasets (codebase v3.0 written; v2.x and v3.0 read) without the `lerobot` package.

`writer.LeRobotSink` (the `--format lerobot` sink), `reader.LeRobotEpisodes` (random access, decodes only
the sampled frames), `validate.validate_lerobot` (checks a written dataset against its manifest).
"""
