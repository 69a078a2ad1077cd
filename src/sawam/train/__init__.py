"""Training: schedule, checkpoints that lose nothing, the loop (single process, DDP, FSDP)."""
