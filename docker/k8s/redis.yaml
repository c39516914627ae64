# The cache the replicas share: bounded memory, least recently used keys evicted first, nothing on disk (losing it
# costs recomputation, never a wrong answer).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: aras-redis
  labels:
    app.kubernetes.io/name: aras-redis
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: aras-redis
  template:
    metadata:
      labels:
        app.kubernetes.io/name: aras-redis
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 999  # the image's redis user
      containers:
        - name: redis
          image: redis:7.4-alpine
          # $(REDIS_PASSWORD) is expanded by Kubernetes from the aras-redis Secret (deployment.yaml says how to make it).
          args:
            - --requirepass
            - $(REDIS_PASSWORD)
            - --maxmemory
            - 512mb
            - --maxmemory-policy
            - allkeys-lru
            - --save
            - ""
            - --appendonly
            - "no"
          env:
            - name: REDIS_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: aras-redis
                  key: password
            # redis-cli's password (the readiness probe's), kept off its command line.
            - name: REDISCLI_AUTH
              valueFrom:
                secretKeyRef:
                  name: aras-redis
                  key: password
          ports:
            - name: redis
              containerPort: 6379
          resources:
            requests:
              cpu: 100m
              memory: 600Mi
            limits:
              memory: 768Mi
          readinessProbe:
            exec:
              command: ["redis-cli", "ping"]
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: redis
            periodSeconds: 10
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
---
apiVersion: v1
kind: Service
metadata:
  name: aras-redis
  labels:
    app.kubernetes.io/name: aras-redis
spec:
  selector:
    app.kubernetes.io/name: aras-redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
