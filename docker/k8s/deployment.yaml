# The replicas: one GPU each, the image of docker/Dockerfile.gpu (push it to your registry and name it below), the
# model checkpoints from the aras-models volume, settings from the aras-settings ConfigMap, the API keys and Redis'
# password from two Secrets made beforehand (README, "Authentication"):
#   kubectl create secret generic aras-keys --from-literal=api-keys="$(openssl rand -hex 32)" \
#     --from-literal=feed-keys="$(openssl rand -hex 32)"
#   kubectl create secret generic aras-redis --from-literal=password="$(openssl rand -hex 32)"
apiVersion: apps/v1
kind: Deployment
metadata:
  name: aras
  labels:
    app.kubernetes.io/name: aras
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: aras
  template:
    metadata:
      labels:
        app.kubernetes.io/name: aras
    spec:
      # Off: Kubernetes would otherwise set ARAS_PORT=tcp://... (and more ARAS_* variables) for the Service named
      # aras, which the service reads as its own settings.
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: aras
          image: registry.example.com/aras:gpu-0.1.0
          ports:
            - name: http
              containerPort: 8000
          envFrom:
            - configMapRef:
                name: aras-settings
          env:
            # Files of the aras-keys Secret (one key a line; several for a rotation), read when a replica starts.
            - name: ARAS_API_KEYS
              value: "@/etc/aras/keys/api-keys"
            - name: ARAS_FEED_KEYS
              value: "@/etc/aras/keys/feed-keys"
            # Hex (openssl rand -hex) needs no escaping in the URL; $(REDIS_PASSWORD) is expanded by Kubernetes.
            - name: REDIS_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: aras-redis
                  key: password
            - name: ARAS_REDIS_URL
              value: "redis://:$(REDIS_PASSWORD)@aras-redis:6379/0"
            # Only for a hosted VLM: kubectl create secret generic aras-openai --from-literal=api-key=...
            - name: ARAS_OPENAI_API_KEY
              valueFrom:
                secretKeyRef:
                  name: aras-openai
                  key: api-key
                  optional: true
          resources:
            requests:
              cpu: "2"
              memory: 8Gi
            limits:
              memory: 16Gi
              nvidia.com/gpu: 1
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
            - name: keys
              mountPath: /etc/aras/keys
              readOnly: true
          # The HTTP port opens once the models are on the GPU: up to 5 minutes before liveness counts.
          startupProbe:
            httpGet:
              path: /livez
              port: http
            periodSeconds: 5
            failureThreshold: 60
          livenessProbe:
            httpGet:
              path: /livez
              port: http
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          # 503 while a worker is down (it is restarted) or Redis refuses the password; still 200 while Redis is away
          # (the cache falls back to this replica's memory: README, "Deployment"), since every replica would fail it
          # at once.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: aras-models
            readOnly: true
        - name: keys
          secret:
            secretName: aras-keys
