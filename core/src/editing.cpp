// editing: implementation pending.
