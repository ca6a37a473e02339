FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md ./
COPY schemas schemas
COPY storage storage
COPY worker worker
RUN pip install --no-cache-dir ".[worker,s3]" flower
ENV MESHRAG_HOME=/data
CMD ["meshrag", "worker"]
