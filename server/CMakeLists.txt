# server: pending
