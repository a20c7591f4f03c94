"""Training: data from recordings (data), the trainer loop (trainer), checkpoints, allocator tuning, and the timed
standard work (bench)."""
