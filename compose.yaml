# A local Keepout cluster: two API replicas and two Celery workers (one per lane) sharing PostgreSQL
# and RabbitMQ, all from the project's own image. `docker compose up --build`, then talk to either API
# (http://127.0.0.1:8001 or :8002) with the key below. The README's "Scale-out" section runs the same
# cluster without containers.
x-keepout: &keepout
  build: .
  image: keepout
  environment: &keepout-env
    KEEPOUT_API_KEY: local-cluster-key-change-me
    KEEPOUT_DATABASE_URL: postgresql://keepout:keepout@postgres:5432/keepout
    KEEPOUT_BROKER_URL: amqp://keepout:keepout@rabbitmq:5672//
  depends_on:
    postgres: {condition: service_healthy}
    rabbitmq: {condition: service_healthy}

services:
  postgres:
    image: postgres:15
    environment: {POSTGRES_USER: keepout, POSTGRES_PASSWORD: keepout, POSTGRES_DB: keepout}
    volumes: [postgres-data:/var/lib/postgresql/data]
    healthcheck: {test: ["CMD", "pg_isready", "-U", "keepout"], interval: 2s, retries: 30}

  rabbitmq:
    image: rabbitmq:3
    environment: {RABBITMQ_DEFAULT_USER: keepout, RABBITMQ_DEFAULT_PASS: keepout}
    volumes: [rabbitmq-data:/var/lib/rabbitmq]
    healthcheck: {test: ["CMD", "rabbitmq-diagnostics", "-q", "ping"], interval: 5s, retries: 30}

  api1:
    <<: *keepout
    command: ["keepout", "serve", "--workers", "0"]
    ports: ["127.0.0.1:8001:8000"]

  api2:
    <<: *keepout
    command: ["keepout", "serve", "--workers", "0"]
    ports: ["127.0.0.1:8002:8000"]

  worker-small:
    <<: *keepout
    command: ["keepout", "worker", "--queues", "small", "--concurrency", "2"]
    healthcheck: {disable: true}

  worker-big:
    <<: *keepout
    command: ["keepout", "worker", "--queues", "big", "--concurrency", "1"]
    healthcheck: {disable: true}

volumes:
  postgres-data:
  rabbitmq-data:
