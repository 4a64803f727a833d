"""Running the model: the per-capture step (one filter, or a Gaussian sum over spin modes), batched
(`track`, `ekf`, sharded) and streaming (`Tracker`), the public boundary that checks inputs before anything
is traced, compiled programs kept on disk, and the frozen predictor."""
