// hierarchy: implementation pending.
