apiVersion: v1
kind: Namespace
metadata:
  name: zforce
  labels: {app.kubernetes.io/name: zforce}
