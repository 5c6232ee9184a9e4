// mls: implementation pending.
