// synthesis: implementation pending.
