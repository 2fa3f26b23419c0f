"""Run by pvbatch (ParaView 5.11): open an XDMF time series and print what ParaView sees as JSON."""
import json
import sys

from paraview.simple import XDMFReader, UpdatePipeline, servermanager

reader = XDMFReader(FileNames=[sys.argv[1]])
reader.UpdatePipelineInformation()
times = list(reader.TimestepValues) if reader.TimestepValues else []
out = {"times": times, "arrays": {}, "points": 0}
for t in times or [0.0]:
    UpdatePipeline(time=t, proxy=reader)
    stack = [servermanager.Fetch(reader)]
    while stack:  # dolfinx writes one grid per function: walk every leaf block
        block = stack.pop()
        if block.IsA("vtkMultiBlockDataSet"):
            stack += [block.GetBlock(i) for i in range(block.GetNumberOfBlocks())]
            continue
        pd = block.GetPointData()
        out["points"] = max(out["points"], block.GetNumberOfPoints())
        for i in range(pd.GetNumberOfArrays()):
            arr = pd.GetArray(i)
            out["arrays"].setdefault(arr.GetName(), []).append(
                {"t": t, "components": arr.GetNumberOfComponents(), "range": list(arr.GetRange(-1))})
print("PVJSON" + json.dumps(out))
