"""The broker backend (``KEEPOUT_BROKER_URL``): jobs run as Celery tasks on workers anywhere.

The job store stays the truth and the broker is a courier: a message only names a job; a worker claims
the job in the store before running it, so a duplicate or redelivered message runs nothing twice, and
stores the result fenced on its claim, so a result is stored once.
"""
