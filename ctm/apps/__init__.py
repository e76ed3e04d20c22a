"""What starts and studies runs: the launcher and its forkserver, placement and the agent, campaigns and Dask, evaluation, reports, the reproduction, ctm bench."""
