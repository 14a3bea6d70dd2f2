# The Zenoh router of a run: a Deployment of one pod and a Service on port 7447.
# Every other marl pod connects to tcp/marl-router:7447. To let workers outside the
# cluster join, expose the Service (type LoadBalancer or NodePort) and point their
# --connect at that address.
#
# The router is a single Zenoh router with no state worth keeping: when it restarts,
# clients reconnect by themselves and re-declare their subscriptions.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: marl-router
  labels:
    app.kubernetes.io/name: marl
    app.kubernetes.io/component: router
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: marl
      app.kubernetes.io/component: router
  template:
    metadata:
      labels:
        app.kubernetes.io/name: marl
        app.kubernetes.io/component: router
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
      containers:
        - name: router
          image: marl-zenoh:latest   # build with deploy/docker/Dockerfile, push to your registry
          imagePullPolicy: IfNotPresent
          args:
            - router
            - --config
            - /etc/marl/router.json5
            - --listen
            - tcp/0.0.0.0:7447
          ports:
            - name: zenoh
              containerPort: 7447
              protocol: TCP
          readinessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: zenoh
            initialDelaySeconds: 10
            periodSeconds: 20
          resources:
            requests:
              cpu: "500m"
              memory: 256Mi
            limits:
              memory: 1Gi
          volumeMounts:
            - name: config
              mountPath: /etc/marl
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: marl-config
---
apiVersion: v1
kind: Service
metadata:
  name: marl-router
  labels:
    app.kubernetes.io/name: marl
    app.kubernetes.io/component: router
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: marl
    app.kubernetes.io/component: router
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
      protocol: TCP
