// io: implementation pending.
