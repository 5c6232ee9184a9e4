// io_text: implementation pending.
