// point_set: implementation pending.
