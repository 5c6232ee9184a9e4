# Service tests: owned by the service work (issue 3).
