"""Running a dataset job: work units, engines that run them (inline, process pool, Ray), the job itself.

Sources and formats do not import this package except for `units` (the unit and its writer), so a new
engine or post-step never touches them."""
