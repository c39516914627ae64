# ARAS replicas behind nginx, sharing one Redis; the `vlm` profile adds a local VLM (vLLM) on a GPU.
# From the repository root (README, "Deployment"):
#   docker compose -f docker/compose.yaml up -d --build                            # http://localhost:8000
#   docker compose -f docker/compose.yaml up -d --scale aras=5                     # more (or fewer) replicas
#   docker compose -f docker/compose.yaml --env-file docker/vlm.env up -d --build  # + Qwen2.5-VL-3B on a GPU
# The keys and the Redis password come from the shell that runs compose (README, "Authentication"):
#   export ARAS_API_KEYS=$(openssl rand -hex 32) ARAS_FEED_KEYS=$(openssl rand -hex 32) \
#     ARAS_REDIS_PASSWORD=$(openssl rand -hex 32)
name: aras

# Mounted as files under /run/secrets/, never written in this file or an image.
secrets:
  api_keys:
    environment: ARAS_API_KEYS
  feed_keys:
    environment: ARAS_FEED_KEYS
  redis_password:
    environment: ARAS_REDIS_PASSWORD

services:
  aras:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: aras:cpu
    deploy:
      replicas: 3
    secrets: [api_keys, feed_keys]
    environment:
      # Every endpoint but /livez and /readyz needs one of these keys; publishing to the dashboard feed a feed key.
      ARAS_API_KEYS: "@/run/secrets/api_keys"
      ARAS_FEED_KEYS: "@/run/secrets/feed_keys"
      # Hex (openssl rand -hex) needs no escaping in a URL; compose stops with this message when it is not set.
      ARAS_REDIS_URL: redis://:${ARAS_REDIS_PASSWORD:?export ARAS_REDIS_PASSWORD (README, Authentication)}@redis:6379/0
      # Workers per replica; the default (one per CPU core) would count the host's cores in every replica.
      ARAS_DEVICES: ${ARAS_DEVICES:-cpu,cpu}
      # heuristic: the embedded classical CV (not a VLM). docker/vlm.env sets openai, pointing at the vllm service.
      ARAS_REASONER: ${ARAS_REASONER:-heuristic}
      ARAS_OPENAI_BASE_URL: ${ARAS_OPENAI_BASE_URL:-http://vllm:8000/v1}
      ARAS_OPENAI_MODEL: ${ARAS_OPENAI_MODEL:-Qwen/Qwen2.5-VL-3B-Instruct}
      # No value: passed through from the shell that runs compose when set there (a hosted VLM's key), else unset.
      ARAS_OPENAI_API_KEY:
      ARAS_LOG_LEVEL: ${ARAS_LOG_LEVEL:-info}
    # Readiness, not just liveness: nginx starts once the replicas are ready. The service does not wait for vLLM:
    # until it answers, /reason is `degraded` (and not cached) and /riskmap goes on without the contextual term.
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8000/readyz', timeout=2)"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 60s
    depends_on:
      redis:
        condition: service_healthy
    restart: unless-stopped

  nginx:
    image: nginx:1.28-alpine
    ports:
      - "${ARAS_PUBLISHED_PORT:-8000}:8080"
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8080/nginx-health"]
      interval: 10s
      timeout: 3s
      retries: 3
    depends_on:
      aras:
        condition: service_healthy
    restart: unless-stopped

  redis:
    image: redis:7.4-alpine
    secrets: [redis_password]
    # A cache, not a database: bounded memory, least recently used keys evicted first, nothing written to disk. The
    # password is read from the secret's file at start; through the image's entrypoint, which drops root for redis.
    command:
      - sh
      - -c
      - >-
        exec docker-entrypoint.sh redis-server --requirepass "$$(cat /run/secrets/redis_password)"
        --maxmemory ${ARAS_REDIS_MAXMEMORY:-512mb} --maxmemory-policy allkeys-lru --save "" --appendonly no
    healthcheck:
      # REDISCLI_AUTH: redis-cli's password, kept off its command line.
      test: ["CMD-SHELL", "REDISCLI_AUTH=\"$$(cat /run/secrets/redis_password)\" redis-cli ping | grep -q PONG"]
      interval: 5s
      timeout: 3s
      retries: 5
    restart: unless-stopped

  vllm:
    profiles: ["vlm"]
    image: ${VLLM_IMAGE:-vllm/vllm-openai:v0.11.0}
    # The image's entrypoint is vLLM's OpenAI-compatible server; a short context leaves GPU memory for the cache.
    command:
      - --model
      - ${ARAS_OPENAI_MODEL:-Qwen/Qwen2.5-VL-3B-Instruct}
      - --max-model-len
      - "8192"
    environment:
      # Passed through when set: a token (Qwen2.5-VL is public and needs none), and HF_HUB_OFFLINE=1 for a
      # machine without internet whose ARAS_HF_CACHE already holds the weights.
      HF_TOKEN:
      HF_HUB_OFFLINE:
    volumes:
      # The weights (about 7.5 GB), downloaded on the first start; see the README for a machine without internet.
      - ${ARAS_HF_CACHE:-hf-cache}:/root/.cache/huggingface
    ipc: host
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    healthcheck:
      test: ["CMD", "python3", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8000/health', timeout=2)"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 600s
    restart: unless-stopped

volumes:
  hf-cache:
