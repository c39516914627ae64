# The service's settings (README, "Settings"): every key is an ARAS_* variable, read by each replica at start. The
# keys and ARAS_REDIS_URL (it holds Redis' password) are set from Secrets in deployment.yaml.
apiVersion: v1
kind: ConfigMap
metadata:
  name: aras-settings
  labels:
    app.kubernetes.io/name: aras
data:
  ARAS_HOST: "0.0.0.0"
  ARAS_PORT: "8000"
  ARAS_DEVICES: "cuda:0"
  ARAS_SEGMENTER: "grounded-sam"
  ARAS_GDINO_PATH: "/models/grounding-dino-tiny"
  ARAS_SAM_PATH: "/models/sam-vit-base"
  ARAS_DEPTH: "depth-anything"
  ARAS_DEPTH_MODEL_PATH: "/models/depth-anything"
  # "openai" with ARAS_OPENAI_BASE_URL and ARAS_OPENAI_MODEL for a VLM server (its key: the aras-openai Secret).
  ARAS_REASONER: "heuristic"
  ARAS_LOG_LEVEL: "info"
