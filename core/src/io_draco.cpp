// io_draco: implementation pending.
