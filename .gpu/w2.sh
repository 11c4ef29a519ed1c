# Device call 2 (see build_parts.sh): keeps part 1.
mkdir -p /tmp/wp && cp .wpb/p1 /tmp/wp/ && ls -la /tmp/wp && echo W2 DONE
