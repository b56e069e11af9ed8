// Shared by the two kneenav interop programs: decode any message the reference OpenIGTLink
// library knows, checking its CRC (Unpack(1)), and print it as one line on stdout.
#ifndef KNEENAV_IGTL_COMMON_H
#define KNEENAV_IGTL_COMMON_H

#include <cstdio>
#include <cstring>
#include <list>
#include <string>

#include "igtlMessageHeader.h"
#include "igtlPointMessage.h"
#include "igtlPolyDataMessage.h"
#include "igtlSocket.h"
#include "igtlStringMessage.h"
#include "igtlTransformMessage.h"

// Read one message body into a message of type M; false when its CRC does not match.
template <class M>
bool ReadBody(igtl::Socket* sock, igtl::MessageHeader* header, typename M::Pointer& msg) {
  msg = M::New();
  msg->SetMessageHeader(header);
  msg->AllocatePack();
  if (msg->GetPackBodySize() > 0 &&
      sock->Receive(msg->GetPackBodyPointer(), msg->GetPackBodySize()) != msg->GetPackBodySize())
    return false;
  return (msg->Unpack(1) & igtl::MessageHeader::UNPACK_BODY) != 0;
}

static std::string OneLine(const char* text) {
  std::string out;
  for (const char* c = text; *c; ++c) out += (*c == '\n' || *c == '\r') ? ' ' : *c;
  return out;
}

// Receive and print one message; returns its type and device ("" when the peer closed).
// Printed lines: STRING dev text | TRANSFORM dev m00..m23 (row-major) |
// POINT dev n group name x y z ... | POLYDATA dev points polygons strips lines vertices
// attributes bad_indices xmin xmax ymin ymax zmin zmax | BADCRC type dev | OTHER type dev size
static bool ReceiveAndPrint(igtl::Socket* sock, std::string& type, std::string& device) {
  igtl::MessageHeader::Pointer header = igtl::MessageHeader::New();
  header->InitPack();
  if (sock->Receive(header->GetPackPointer(), header->GetPackSize()) != header->GetPackSize())
    return false;
  header->Unpack();
  type = header->GetDeviceType();
  device = header->GetDeviceName();
  const char* t = type.c_str();
  const char* d = device.c_str();
  bool ok = true;
  if (type == "STRING") {
    igtl::StringMessage::Pointer m;
    if ((ok = ReadBody<igtl::StringMessage>(sock, header, m)))
      std::printf("STRING %s %s\n", d, OneLine(m->GetString()).c_str());
  } else if (type == "TRANSFORM") {
    igtl::TransformMessage::Pointer m;
    if ((ok = ReadBody<igtl::TransformMessage>(sock, header, m))) {
      igtl::Matrix4x4 mat;
      m->GetMatrix(mat);
      std::printf("TRANSFORM %s", d);
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 4; ++j) std::printf(" %.6f", mat[i][j]);
      std::printf("\n");
    }
  } else if (type == "POINT") {
    igtl::PointMessage::Pointer m;
    if ((ok = ReadBody<igtl::PointMessage>(sock, header, m))) {
      int n = m->GetNumberOfPointElement();
      std::printf("POINT %s %d", d, n);
      for (int i = 0; i < n; ++i) {
        igtl::PointElement::Pointer e;
        m->GetPointElement(i, e);
        igtlFloat32 p[3];
        e->GetPosition(p);
        std::printf(" %s %s %.4f %.4f %.4f", e->GetGroupName()[0] ? e->GetGroupName() : "-",
                    e->GetName()[0] ? e->GetName() : "-", p[0], p[1], p[2]);
      }
      std::printf("\n");
    }
  } else if (type == "POLYDATA") {
    igtl::PolyDataMessage::Pointer m;
    if ((ok = ReadBody<igtl::PolyDataMessage>(sock, header, m))) {
      igtl::PolyDataPointArray* pts = m->GetPoints();
      int n = pts ? pts->GetNumberOfPoints() : 0;
      float lo[3] = {1e30f, 1e30f, 1e30f}, hi[3] = {-1e30f, -1e30f, -1e30f};
      for (int i = 0; i < n; ++i) {
        igtlFloat32 p[3];
        pts->GetPoint(i, p);
        for (int k = 0; k < 3; ++k) {
          if (p[k] < lo[k]) lo[k] = p[k];
          if (p[k] > hi[k]) hi[k] = p[k];
        }
      }
      unsigned int cells[4] = {0, 0, 0, 0}, bad = 0;  // bad: cell indices >= points
      igtl::PolyDataCellArray* arr[4] = {m->GetPolygons(), m->GetTriangleStrips(), m->GetLines(),
                                         m->GetVertices()};
      for (int k = 0; k < 4; ++k) {
        cells[k] = arr[k] ? arr[k]->GetNumberOfCells() : 0;
        for (unsigned int c = 0; c < cells[k]; ++c) {
          std::list<igtlUint32> cell;
          arr[k]->GetCell(c, cell);
          for (std::list<igtlUint32>::iterator i = cell.begin(); i != cell.end(); ++i)
            bad += *i >= (igtlUint32)n;
        }
      }
      std::printf("POLYDATA %s %d %u %u %u %u %d %u %g %g %g %g %g %g\n", d, n, cells[0],
                  cells[1], cells[2], cells[3], m->GetNumberOfAttributes(), bad, lo[0], hi[0],
                  lo[1], hi[1], lo[2], hi[2]);
    }
  } else {
    std::printf("OTHER %s %s %llu\n", t, d, (unsigned long long)header->GetBodySizeToRead());
    sock->Skip(header->GetBodySizeToRead(), 0);
  }
  if (!ok) std::printf("BADCRC %s %s\n", t, d);
  std::fflush(stdout);
  return true;
}

#endif
