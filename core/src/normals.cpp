// normals: implementation pending.
