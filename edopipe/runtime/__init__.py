"""Where work runs: the CPU/GPU allocator and the serial, process and Ray executors."""
