"""One router per resource: health, scenarios, jobs."""
