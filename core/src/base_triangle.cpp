// base_triangle: implementation pending.
