// io_ply: implementation pending.
