// levels: implementation pending.
