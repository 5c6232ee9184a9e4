// clustering: implementation pending.
