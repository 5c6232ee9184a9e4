// details: implementation pending.
