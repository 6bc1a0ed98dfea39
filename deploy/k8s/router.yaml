# The run's Zenoh router: every other role is a client of it (tls/router:7447).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: router
  labels: {app.kubernetes.io/name: zforce, app.kubernetes.io/component: router}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: zforce, app.kubernetes.io/component: router}
  template:
    metadata:
      labels: {app.kubernetes.io/name: zforce, app.kubernetes.io/component: router}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, fsGroup: 10001}
      containers:
        - name: router
          image: zforce:cpu
          args: ["router", "--listen", "tls/0.0.0.0:7447", "--tls", "/certs"]
          ports:
            - {name: zenoh, containerPort: 7447, protocol: TCP}
          # A TCP accept means the session listens; roles that start earlier retry (restarts).
          readinessProbe:
            tcpSocket: {port: zenoh}
            periodSeconds: 5
          resources:
            requests: {cpu: 250m, memory: 256Mi}
            limits: {memory: 1Gi}
          securityContext: {allowPrivilegeEscalation: false}
          volumeMounts:
            - {name: certs, mountPath: /certs, readOnly: true}
      # The TLS key: root's file in a Secret volume, 0440 with the pod's fsGroup (readable by this
      # pod's user only; a Secret volume's default mode, 0644, lets every user read it).
      volumes:
        - name: certs
          secret: {secretName: zforce-tls-router, defaultMode: 0440}
---
apiVersion: v1
kind: Service
metadata:
  name: router
  labels: {app.kubernetes.io/name: zforce, app.kubernetes.io/component: router}
spec:
  selector: {app.kubernetes.io/name: zforce, app.kubernetes.io/component: router}
  ports:
    - {name: zenoh, port: 7447, targetPort: zenoh, protocol: TCP}
